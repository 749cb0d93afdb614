"""Shared fixtures: the paper's rig built independently of the sample spec file."""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import math
import os
import pickle
from datetime import datetime, timezone
from pathlib import Path, PurePath

import numpy as np
import pytest

from stingcal.model import Body, Flexure, RigDynamics, Sting

DURATIONS = Path(__file__).with_name("durations.json")  # seconds per test, measured: the order's only input


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the groups (``--dist loadgroup``, pyproject.toml)
def pytest_collection_modifyitems(config, items):
    """The tests of a module that share one of its module-scoped fixtures (a campaign, a processed store) run
    in one worker, which builds it once; every other test goes to whichever worker is free.

    Then the longest work first (the longest-processing-time rule): each group, or test outside a group,
    ordered by its measured seconds (``tests/durations.json``; a test not listed counts 1 s), the tests
    of a group kept together in their module's order.  pytest-xdist hands the units out in this order
    (``--no-loadscope-reorder``, pyproject.toml), so no worker starts a two-minute test while the other
    finishes the last short ones.  The order changes when a test runs, never what it checks; refresh the
    file with ``STINGCAL_RECORD_DURATIONS=1 python -m pytest``."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d[-1].scope == "module" for d in defs if d):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    seconds = json.loads(DURATIONS.read_text()) if DURATIONS.is_file() else {}

    def unit(item):
        mark = item.get_closest_marker("xdist_group")
        return mark.args[0] if mark else item.nodeid

    cost: dict[str, float] = {}
    first: dict[str, int] = {}
    for i, item in enumerate(items):
        cost[unit(item)] = cost.get(unit(item), 0.0) + seconds.get(item.nodeid, 1.0)
        first.setdefault(unit(item), i)
    items.sort(key=lambda item: (-cost[unit(item)], first[unit(item)]))  # stable: a group keeps its order


_measured: dict[str, float] = {}


def pytest_runtest_logreport(report):
    """With ``STINGCAL_RECORD_DURATIONS`` set, each test's setup, call and teardown seconds, summed."""
    if os.environ.get("STINGCAL_RECORD_DURATIONS"):
        _measured[report.nodeid] = _measured.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session):
    """... written to ``tests/durations.json`` by the process that saw every test (xdist's controller)."""
    if _measured and not hasattr(session.config, "workerinput"):
        DURATIONS.write_text(json.dumps({k: round(v, 1) for k, v in sorted(_measured.items())}, indent=0) + "\n")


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


P68 = math.erf(1 / math.sqrt(2))  # the chance a normal error is within one standard error


def covers(hits: int, n: int, p: float) -> bool:
    """``hits`` of ``n`` intervals of nominal coverage ``p`` is binomially plausible: within 3 sigma, both sides."""
    sd = math.sqrt(n * p * (1 - p))
    return n * p - 3 * sd <= hits <= n * p + 3 * sd


def fit_sine(t: np.ndarray, y: np.ndarray, omega: float) -> complex:
    """Independent least-squares phasor: y ~ Re(a e^{i omega t}) + c (test helper)."""
    X = np.column_stack([np.cos(omega * t), np.sin(omega * t), np.ones_like(t)])
    c, *_ = np.linalg.lstsq(X, y, rcond=None)
    return complex(c[0], -c[1])


# ----------------------------------------------------------------- store backends
import copy
import tomllib
import uuid

SAMPLE_SPEC = tomllib.loads(Path("sample_loads/paper_rig.toml").read_text())


def small_campaign(folder, seed=1, rig_id="VKF-1B", prefix="", bench_day=1, keep_wind=True, duration=2.0):
    """A short simulated campaign of the paper's rig (truth: sample_loads/paper_rig.toml) with renamed ids."""
    from stingcal.simulator import simulate_campaign, spec_from_dict

    raw = copy.deepcopy(SAMPLE_SPEC)
    raw["rig"]["rig_id"] = rig_id
    for b in raw["bench"]:
        b["session_id"] = prefix + b["session_id"]
        b["started_at"] = b["started_at"].replace("2026-12-01", f"2026-12-{bench_day:02d}")
    runs = []
    for r in raw["runs"]:
        if r["condition"] == "wind" and not keep_wind:
            continue
        r = dict(r, run_id=prefix + r["run_id"], duration_s=min(r.get("duration_s", duration), duration))
        runs.append(r)
    raw["runs"] = runs
    return simulate_campaign(spec_from_dict(raw), folder, seed=seed)


def assert_wind_truth(runs: list[dict], spec: dict = SAMPLE_SPEC) -> None:
    """Each wind run's Cmq + Cmalphadot and Cmalpha (a reduction's JSON) within three of its stated standard
    errors of the spec's truth (the sample's: sample_loads/paper_rig.toml), every wind run reduced."""
    truth = {r["run_id"]: r["aero"] for r in spec["runs"] if r["condition"] == "wind"}
    wind = [x for x in runs if x["condition"] == "wind"]
    assert sorted(x["run_id"] for x in wind) == sorted(truth)
    for x in wind:
        for k, true in (("Cmq_plus_Cmalphadot", truth[x["run_id"]]["Cmq_plus_Cmalphadot"]),
                        ("Cmalpha", truth[x["run_id"]]["Cm_alpha"])):
            assert abs(x[k]["value"] - true) < 3 * x[k]["stderr"], (x["run_id"], k, x[k], true)
    assert all(x["Cmalpha"] is None for x in runs if x["condition"] != "wind")  # no flow, no coefficients


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    """A fresh empty database: a SQLite file, or a new database on the test PostgreSQL server."""
    if request.param == "sqlite":
        yield str(tmp_path / "store.sqlite")
        return
    admin = os.environ.get("STINGCAL_TEST_PG_URL")
    if not admin:
        if os.environ.get("CI"):
            pytest.fail("STINGCAL_TEST_PG_URL is not set in CI: .ci/run must start PostgreSQL")
        pytest.skip("no PostgreSQL server (set STINGCAL_TEST_PG_URL, see .ci/postgres.sh)")
    import psycopg

    plain = admin.replace("postgresql+psycopg://", "postgresql://")
    name = f"stingcal_t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    yield admin.rsplit("/", 1)[0] + "/" + name
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def rigid_sting_readings(raw: dict) -> dict[str, float]:
    """The omega_nf [rad/s] a rigid-sting reading of each vacuum and bench record of a campaign spec gives,
    from the true coupled model: a free record's is its model mode's eigenvalue ``|s|``; a forced record's is
    ``sqrt(-M_theta_f / I)`` with ``I = -(Re B + M_theta_f) / omega^2`` from the beam moment per flexure angle
    ``B`` at its frequency (the rigid equation ``B = -omega^2 I - M_theta_f - i omega M_thetadot_f``).  A rigid
    tare, a weighted mean of its records' readings, lies between the lowest and the highest."""
    from stingcal.model import frequency_response, modes
    from stingcal.simulator import run_dynamics, spec_from_dict

    spec = spec_from_dict(raw)
    out = {}
    for run in raw["runs"]:
        if run["condition"] == "wind":
            continue
        dyn, _ = run_dynamics(spec, run)
        if run["technique"] == "free":
            out[run["run_id"]] = next(m.omega_n for m in modes(dyn) if m.kind == "model")
        else:
            omega = 2 * math.pi * run["frequency_hz"]
            B = 1.0 / frequency_response(dyn, omega).theta_f
            I_app = -(B.real + dyn.M_theta_f_eff) / omega**2
            out[run["run_id"]] = math.sqrt(-dyn.M_theta_f_eff / I_app)
    return out


def moving_sting_record(s, c, ctx, D, Ma):
    """``(W_r, eps, B)`` per unit ``theta_f`` of a record at ``s`` with derivatives ``D``, ``M_alpha`` and no
    static loads: the moment equation (physics.md section 4) and the sting's eqs. 15-20 (section 6), three
    complex equations linear in the three, solved by numpy."""
    Vc = ctx.V * math.cos(ctx.alpha_m)
    M_eff = c.M_theta_f

    def residual(u):
        W, e, B = u
        a_hat = (1 + e) - s * W / Vc
        mom = Ma * a_hat + s * (1 + e) * D - (s**2 * c.I_y * (1 + e) + s**2 * ctx.m * ctx.x_cg * W - M_eff
                                              - s * c.M_thetadot_f - B)
        F_p = ctx.F_N_alpha * a_hat - (ctx.m + c.m_t) * s**2 * W - ctx.m * ctx.x_cg * s**2 * (1 + e)
        M_p = -(M_eff + s * c.M_thetadot_f + B) - c.J_t * s**2 * e
        st = (1 + c.sting_beta * s) * np.array([W, e]) - c.G @ np.array([F_p, M_p])
        return np.array([mom, *st])

    r0 = residual((0j, 0j, 0j))
    A = np.column_stack([residual(np.eye(3)[k]) - r0 for k in range(3)])
    return np.linalg.solve(A, -r0)


# ----------------------------------------------------------------- work shared across tests and workers


@pytest.fixture(scope="session")
def shared_dir(tmp_path_factory) -> Path:
    """A folder every process of this pytest run shares and no other run sees: the pytest-xdist workers'
    base folders' parent (``pytest-N``), or the base folder itself without xdist."""
    base = tmp_path_factory.getbasetemp()
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared"
    folder.mkdir(exist_ok=True)
    return folder


def computed_once(folder: Path, key: str, compute):
    """``compute()`` made once per ``key`` in this run, by whichever worker asks first, and a fresh copy of
    it (unpickled) for every caller, the first included: the others wait on the key's lock while it is made,
    so two workers never make it at once, and a result is either complete on disk or absent (written to a
    temporary name, then renamed).  A ``compute`` that raises leaves nothing: the next caller tries again."""
    path = folder / f"{key}.pickle"
    with open(folder / f"{key}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this process dies
        if path.exists():
            blob = path.read_bytes()
        else:
            blob = pickle.dumps(compute())
            part = path.with_name(f"{path.name}.{os.getpid()}.part")
            part.write_bytes(blob)
            os.replace(part, path)
    return pickle.loads(blob)


class _PathsAsText(pickle.Pickler):
    """Pickles every path as its text (a path pickles as its parts, which hides a folder's name)."""

    def reducer_override(self, obj):
        return (str, (str(obj),)) if isinstance(obj, PurePath) else NotImplemented


def flat_pickle(obj) -> bytes:
    """``obj`` pickled with its paths as text: to hash, or to search for a folder's name; never unpickled."""
    buf = io.BytesIO()
    _PathsAsText(buf, protocol=4).dump(obj)
    return buf.getvalue()


def diagnosis_key(campaign, baseline=(), alpha=0.01, constants=None, history=None) -> str:
    """What :func:`stingcal.discrepancy.diagnose_campaign` is a function of: the loaded campaign (its
    records, bench points, headers), the baseline, the level, the constants and the history, every copy of
    the campaign's folder name replaced by one placeholder, so that the same campaign simulated into two
    tests' folders is one key (a diagnosis that quotes the folder is not shared: :func:`share_diagnoses`)."""
    root = str(campaign.root).encode()
    h = hashlib.sha256(flat_pickle((campaign, tuple(baseline), float(alpha), constants)).replace(root, b"<root>"))
    h.update(json.dumps(history, sort_keys=True, default=str).encode().replace(root, b"<root>"))
    return "diagnosis-" + h.hexdigest()[:32]


def share_diagnoses(folder: Path, setattr_, *also) -> None:
    """Make each distinct diagnosis once in this run: ``diagnose_campaign``, wherever the library and the CLI
    call it, made by the finder the first time its inputs (:func:`diagnosis_key`) are seen in any worker and
    read back from ``folder`` after that.  The finder is deterministic, so a test sees the very diagnosis it
    would have made; only tests whose check is not the equality of two diagnoses take this (the same
    campaign diagnosed again in another test, another backend, a second ``process --amend`` of the demo).
    ``setattr_``: a :class:`pytest.MonkeyPatch`'s ``setattr``, which undoes it after the test or module;
    ``also``: modules that imported the name themselves (a test module)."""
    import stingcal.amend
    import stingcal.discrepancy
    import stingcal.discrepancy.finder
    import stingcal.plan.decide

    finder = stingcal.discrepancy.finder.diagnose_campaign
    finder = getattr(finder, "finder", finder)

    def diagnose_campaign(campaign, *args, **kwargs):
        try:
            key = diagnosis_key(campaign, *args, **kwargs)
        except (pickle.PicklingError, TypeError, AttributeError):  # inputs that do not pickle: not shared
            return finder(campaign, *args, **kwargs)
        own = str(campaign.root)
        tagged = computed_once(folder, key, lambda: (own, finder(campaign, *args, **kwargs)))
        if own != tagged[0] and tagged[0].encode() in flat_pickle(tagged[1]):
            return finder(campaign, *args, **kwargs)  # it names the other test's folder: made here again
        return tagged[1]

    diagnose_campaign.finder = finder  # applied twice (a module's and a test's), it still calls the finder
    for module in (stingcal.discrepancy, stingcal.discrepancy.finder, stingcal.amend, stingcal.plan.decide, *also):
        if hasattr(module, "diagnose_campaign"):
            setattr_(module, "diagnose_campaign", diagnose_campaign)


@pytest.fixture
def shared_diagnoses(request, shared_dir, monkeypatch) -> None:
    """:func:`share_diagnoses` for one test (its module's own ``diagnose_campaign`` included)."""
    share_diagnoses(shared_dir, monkeypatch.setattr, request.module)
