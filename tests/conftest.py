"""Shared fixtures: the paper's rig built independently of the sample spec file."""

from __future__ import annotations

import math
from datetime import datetime, timezone

import numpy as np
import pytest

from stingcal.model import Body, Flexure, RigDynamics, Sting

PAPER_I_Y = 938.0 / 53.92**2  # slug-ft^2, from the paper's corrected omega_nf


def paper_sting(beta: float = 0.0) -> Sting:
    """1.5 in steel cantilever, 2.4 ft long."""
    EI = 29e6 * 144 * math.pi * (1.5 / 12) ** 4 / 64
    return Sting.cantilever(2.4, EI, m_t=0.30, J_t=0.010, beta=beta, d=0.5)


@pytest.fixture
def paper_dyn() -> RigDynamics:
    """Paper's unbalanced bench configuration, flexible sting, vacuum."""
    return RigDynamics(body=Body(I_y=PAPER_I_Y, m=0.6, x_cg=0.233 / 0.6),
                       flexure=Flexure(M_theta_f=-938.0, M_thetadot_f=-0.04), sting=paper_sting())


@pytest.fixture
def t0() -> datetime:
    return datetime(2026, 12, 3, 14, 5, 12, tzinfo=timezone.utc)


def fit_sine(t: np.ndarray, y: np.ndarray, omega: float) -> complex:
    """Independent least-squares phasor: y ~ Re(a e^{i omega t}) + c (test helper)."""
    X = np.column_stack([np.cos(omega * t), np.sin(omega * t), np.ones_like(t)])
    c, *_ = np.linalg.lstsq(X, y, rcond=None)
    return complex(c[0], -c[1])
