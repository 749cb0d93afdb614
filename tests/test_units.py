import math

import pytest

from stingcal.units import UNITS, split_name, to_base


@pytest.mark.parametrize("name, quantity, suffix", [
    ("applied_moment_inlb", "applied_moment", "inlb"),
    ("applied_moment_ftlb", "applied_moment", "ftlb"),
    ("damping_ftlbs_per_rad", "damping", "ftlbs_per_rad"),
    ("normal_force_slope_lb_per_rad", "normal_force_slope", "lb_per_rad"),
    ("ref_area_ft2", "ref_area", "ft2"),
    ("I_y_slugft2", "I_y", "slugft2"),
    ("t_s", "t", "s"),
    ("beam_mV", "beam", "mV"),
    ("z_in", "z", "in"),
    ("alpha_m_deg", "alpha_m", "deg"),
])
def test_split_name_takes_longest_suffix(name, quantity, suffix):
    assert split_name(name) == (quantity, UNITS[suffix])


@pytest.mark.parametrize("name", ["point", "mach", "direction", "applied_moment_Nm", "_ft"])
def test_split_name_none_without_accepted_suffix(name):
    assert split_name(name) is None


def test_conversions_to_base():
    assert to_base(12.0, UNITS["in"]) == pytest.approx(1.0)
    assert to_base(12.0, UNITS["inlb"]) == pytest.approx(1.0)
    assert to_base(180.0, UNITS["deg"]) == pytest.approx(math.pi)
    assert to_base(1500.0, UNITS["mV"]) == pytest.approx(1.5)
