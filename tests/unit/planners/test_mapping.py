import numpy as np
import pytest

from planners.mapping import (
    boundary_mapping,
    bspline_knots,
    bspline_mapping,
    make_mapping,
    mapping_basis,
    polynomial_mapping,
    time_derivatives,
)
from planners.virtual import solve_path

WP = np.array([[0, 0, 0], [3, 2, -1], [6, 0, 0.0]])


@pytest.mark.parametrize("make", [bspline_mapping, polynomial_mapping])
def test_boundary_values_and_vanishing_derivatives(make):
    m = make(np.array([9.5, 12.0, 15.0, 20.0, 30.0, 39.75]))
    d = m.derivatives(np.array([0.0, 1.0]))
    np.testing.assert_allclose(d[0], [9.5, 39.75], rtol=1e-12)
    np.testing.assert_allclose(d[1:], 0.0, atol=1e-6)  # eq. 6.8
    assert m.minimum() > 0


def test_duration_is_integral_and_inverse_time():
    m = bspline_mapping(np.array([2.0, 5.0, 1.0, 3.0]))
    tau = np.linspace(0, 1, 200001)
    assert m.duration == pytest.approx(np.trapezoid(m.spline(tau), tau), rel=1e-9)
    t = np.linspace(0, m.duration, 777)
    np.testing.assert_allclose(m.time(m.tau_at(t)), t, atol=1e-10)


def test_constant_mapping_scales_derivatives():
    m = bspline_mapping(np.full(5, 4.0))
    p = solve_path(WP, np.array([0, 0.4, 1.0]))
    tau = np.linspace(0, 1, 11)
    x = time_derivatives(p.derivatives(tau), m.derivatives(tau))
    for r in range(5):
        np.testing.assert_allclose(x[r], p(tau, r) / 4.0**r, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("make", [bspline_mapping, polynomial_mapping])
def test_chain_rule_matches_numerical_differentiation(make):
    """Eqs. 6.4-6.7 against finite differences of the mapped trajectory in time."""
    m = make(np.array([9.5, 12.0, 15.0, 20.0, 30.0, 39.75]))
    p = solve_path(WP, np.array([0, 0.4, 1.0]))
    t = np.linspace(0, m.duration, 100001)
    tau = m.tau_at(t)
    x = time_derivatives(p.derivatives(tau), m.derivatives(tau))
    dt = t[1] - t[0]
    for r in range(1, 5):
        num = np.gradient(x[r - 1], dt, axis=0)
        err = np.abs(num[10:-10] - x[r][10:-10]).max() / np.abs(x[r]).max()
        assert err < 1e-6, (r, err)


def test_heading_maps_like_position():
    m = bspline_mapping(np.array([3.0, 6.0, 2.0]))
    theta = np.stack([np.full(4, 0.3), np.full(4, 2.0), np.full(4, -1.0)])
    tau = np.linspace(0.2, 0.8, 4)
    lam = m.derivatives(tau)
    y = time_derivatives(theta, lam)
    np.testing.assert_allclose(y[1], 2.0 / lam[0])
    np.testing.assert_allclose(y[2], -lam[1] / lam[0] ** 3 * 2.0 + (-1.0) / lam[0] ** 2)


def test_boundary_mapping_is_a_smooth_step():
    m = boundary_mapping(2.0, 6.0, n_values=8)
    assert m.start == pytest.approx(2.0) and m.end == pytest.approx(6.0)
    assert m.duration == pytest.approx(4.0, rel=0.02)
    with pytest.raises(ValueError, match="> 0"):
        bspline_mapping(np.array([-1.0, 2.0]))


@pytest.mark.parametrize("kind", ["bspline", "polynomial"])
def test_mapping_basis_is_the_linear_map_of_the_values(kind):
    # lambda^(r)(tau) = B[r] @ values and T = w @ values, for any positive values
    rng = np.random.default_rng(3)
    tau = np.linspace(0.0, 1.0, 57)
    n = 12 if kind == "polynomial" else 25
    basis, w = mapping_basis(kind, n, tau)
    for _ in range(3):
        v = rng.uniform(2.0, 40.0, n)
        m = make_mapping(kind, v)
        d = m.derivatives(tau, 3)
        got = np.einsum("rnj,j->rn", basis, v)
        for r in range(4):  # each order to its own scale (the third derivative is large)
            np.testing.assert_allclose(got[r], d[r], rtol=0, atol=1e-9 * np.abs(d[r]).max())
        assert w @ v == pytest.approx(m.duration, rel=1e-10)


def test_graded_knots_keep_the_boundary_matching():
    # u^grade inner knots crowd towards tau = 0; lambda(0), lambda(1) and eq. 6.8 still hold
    uniform, graded = bspline_knots(25), bspline_knots(25, grade=2.0)
    inner_u, inner_g = uniform[6:-6], graded[6:-6]
    np.testing.assert_allclose(inner_g, inner_u**2, rtol=1e-12)
    assert inner_g[0] < inner_u[0] / 10
    v = np.linspace(300.0, 40.0, 25)
    m = bspline_mapping(v, grade=2.0)
    d = m.derivatives(np.array([0.0, 1.0]))
    np.testing.assert_allclose(d[0], [300.0, 40.0], rtol=1e-12)
    np.testing.assert_allclose(d[1:], 0.0, atol=1e-6)
    basis, w = mapping_basis("bspline", 25, np.linspace(0, 1, 31), grade=2.0)
    np.testing.assert_allclose(basis[0] @ v, m.spline(np.linspace(0, 1, 31)), rtol=1e-12)
    assert w @ v == pytest.approx(m.duration, rel=1e-12)
    with pytest.raises(ValueError, match="grade"):
        bspline_knots(25, grade=0.5)
    with pytest.raises(ValueError, match="B-spline mapping only"):
        make_mapping("polynomial", v[:8], grade=2.0)
