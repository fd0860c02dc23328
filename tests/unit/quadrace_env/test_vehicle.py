import numpy as np
import pytest

from quadrace_env.vehicle import LAYOUT_NAMES, Layout, Vehicle, load_vehicle

C = 8.004e-4


def thesis_matrix(name):
    """Eqs. 7.19, 7.21, 7.23 written out from the thesis."""
    if name == "standard":
        d = 0.315
        return np.array([[1, 1, 1, 1], [0, -d, 0, d], [d, 0, -d, 0], [-C, C, -C, C]])
    if name == "cross":
        d = 0.223
        return np.array([[1, 1, 1, 1], [d, -d, -d, d], [d, d, -d, -d], [-C, C, -C, C]])
    d1, d2 = 0.256, 0.183
    return np.array([[1, 1, 1, 1], [d2, -d2, -d2, d2], [d1, d1, -d1, -d1], [-C, C, -C, C]])


def test_layout_names():
    assert set(LAYOUT_NAMES) == {"standard", "cross", "h-shape"}


@pytest.mark.parametrize("name", ["standard", "cross", "h-shape"])
def test_allocation_matches_thesis(name):
    v = load_vehicle(name)
    np.testing.assert_allclose(v.allocation, thesis_matrix(name), rtol=0, atol=1e-15)
    np.testing.assert_allclose(v.allocation @ v.allocation_inv, np.eye(4), atol=1e-9)


@pytest.mark.parametrize(
    ("name", "det"),
    [
        ("standard", 8 * C * 0.315**2),
        ("cross", 16 * C * 0.223**2),
        ("h-shape", 16 * C * 0.256 * 0.183),
    ],
)
def test_allocation_determinant(name, det):
    assert np.linalg.det(load_vehicle(name).allocation) == pytest.approx(det, rel=1e-12)


def test_thesis_vehicle_defaults():
    v = load_vehicle()
    assert v.mass == 4.34 and v.gravity == 9.81
    np.testing.assert_array_equal(np.diag(v.inertia), [0.0820, 0.0845, 0.1377])
    assert (v.thrust_min, v.thrust_max, v.torque_coefficient) == (0.0, 12.0, 8.004e-4)
    assert v.hover_fraction == pytest.approx(4.34 * 9.81 / 48.0)


def test_hover_needs_quarter_weight(vehicle):
    thrusts = vehicle.rotor_thrusts([vehicle.mass * vehicle.gravity, 0, 0, 0])
    np.testing.assert_allclose(thrusts, vehicle.mass * vehicle.gravity / 4, rtol=1e-12)
    np.testing.assert_allclose(vehicle.wrench(thrusts), [vehicle.mass * 9.81, 0, 0, 0], atol=1e-12)


def test_total_arm_length_matches_eq_2_8():
    # Table 2.1 was chosen so that eq. 2.8 gives (nearly) the same d_total for all layouts.
    totals = [load_vehicle(n).layout.total_arm_length for n in LAYOUT_NAMES]
    assert max(totals) / min(totals) < 1.003


def test_moment_signs_from_geometry():
    # Front rotor up (standard rotor 1 at +b1): nose pitches up, i.e. M2 > 0 (FRD).
    v = load_vehicle("standard")
    w = v.wrench(np.array([1.0, 0, 0, 0]))
    assert w[2] == pytest.approx(0.315) and w[1] == 0
    # Right rotor (rotor 2 at +b2) pushes the right side up: roll left, M1 < 0.
    assert v.wrench(np.array([0, 1.0, 0, 0]))[1] == pytest.approx(-0.315)


def test_unknown_layout_names_choices():
    with pytest.raises(ValueError, match=r"unknown layout 'octo'.*cross"):
        load_vehicle("octo")


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"mass": 0.0}, "mass"),
        ({"mass": -1.0}, "mass"),
        ({"inertia": [0.1, -0.1, 0.1]}, "inertia"),
        ({"inertia": [0.1, 0.1]}, "inertia"),
        ({"thrust_max": -1.0}, "thrust_max"),
        ({"torque_coefficient": 0.0}, "torque_coefficient"),
        ({"motor_time_constant": -0.1}, "motor_time_constant"),
    ],
)
def test_bad_parameters_name_the_field(override, field):
    with pytest.raises(ValueError, match=field):
        load_vehicle("standard", **override)


def test_unknown_override_rejected():
    with pytest.raises(ValueError, match="unknown vehicle field"):
        load_vehicle("standard", weight=3.0)


def test_singular_allocation_rejected():
    same_spin = Layout("bad", np.array([[1, 0], [0, 1], [-1, 0], [0, -1]]) * 0.3, np.ones(4))
    with pytest.raises(ValueError, match="singular"):
        Vehicle(layout=same_spin)
    collinear = Layout("line", np.array([[0.1, 0], [0.2, 0], [-0.1, 0], [-0.2, 0]]), [-1, 1, -1, 1])
    with pytest.raises(ValueError, match="singular"):
        Vehicle(layout=collinear)


def test_layout_shape_checked():
    with pytest.raises(ValueError, match="rotor_positions"):
        Layout("tri", np.zeros((3, 2)), [1, -1, 1])
    with pytest.raises(ValueError, match="yaw_signs"):
        Layout("x", np.eye(4, 2), [1, 2, 1, -1])


def test_replace_and_frozen():
    v = load_vehicle("cross")
    heavy = v.replace(mass=5.0)
    assert heavy.mass == 5.0 and heavy.hover_thrust == pytest.approx(5.0 * 9.81 / 4)
    assert heavy.layout is v.layout
    with pytest.raises(ValueError):
        v.allocation[0, 0] = 2.0
    with pytest.raises(AttributeError):
        v.mass = 3.0  # type: ignore[misc]
