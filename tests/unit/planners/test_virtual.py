import numpy as np
import pytest
from scipy.integrate import simpson

from planners.errors import PlannerError
from planners.random_paths import random_planar_waypoints
from planners.tau import optimise_tau
from planners.virtual import solve_path, virtual_conditions

# Thesis 5.1.4 (Tables 5.1, 5.2): a planar example
WP = np.array([[0, 5, 0], [0, 4, 0], [1, 3, 0], [4, 6, 0], [5, 5, 0.0]])
START = np.full((4, 3), np.nan)
START[:, 0] = [-5, 0, 0, 0]
START[:3, 1] = [4, 0, 0]
END = np.full((4, 3), np.nan)
END[0, :2] = [0, -5]
TAU_THESIS = np.array([0, 0.38, 0.51, 0.86, 1.0])


def rest_conditions():
    c = np.zeros((4, 3))
    return c


@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
@pytest.mark.parametrize("basis", ["chebyshev", "legendre", "monomial"])
def test_conditions_met_exactly(kind, basis):
    p = solve_path(WP, TAU_THESIS, START, END, kind=kind, basis=basis)
    d = p.derivatives(TAU_THESIS)
    # "relative" = relative to the size of that derivative along the path
    scale = np.abs(p.derivatives(np.linspace(0, 1, 2001))).max(axis=(1, 2))
    np.testing.assert_allclose(d[0], WP, rtol=0, atol=1e-9 * scale[0])
    for r in range(4):
        for a in range(3):
            if np.isfinite(START[r, a]):
                assert abs(d[r + 1, 0, a] - START[r, a]) <= 1e-9 * scale[r + 1]
            if np.isfinite(END[r, a]):
                assert abs(d[r + 1, -1, a] - END[r, a]) <= 1e-9 * scale[r + 1]


def test_degree_is_conditions_minus_one():
    p = solve_path(WP, TAU_THESIS, START, END)
    assert p.degrees == (9, 8, 4)  # eq. 5.12: 10 conditions on axis 1, 9 on axis 2


@pytest.mark.parametrize("kind", ["polynomial", "piecewise"])
def test_exact_cost_equals_dense_quadrature(kind):
    p = solve_path(WP, TAU_THESIS, START, END, kind=kind)
    tau = np.linspace(0, 1, 40001)
    dense = simpson(np.sum(p(tau, 1) ** 2, axis=-1), x=tau)
    assert p.cost == pytest.approx(dense, rel=1e-9)


def test_basis_does_not_change_polynomial():
    tau = np.linspace(0, 1, 101)
    ref = solve_path(WP, TAU_THESIS, START, END, basis="chebyshev").derivatives(tau)
    for basis in ("legendre", "monomial"):
        other = solve_path(WP, TAU_THESIS, START, END, basis=basis).derivatives(tau)
        # monomials are the worst-conditioned basis (cond ~1e7 here): a looser bound
        np.testing.assert_allclose(other, ref, rtol=0, atol=1e-6 * np.abs(ref).max())


def test_thesis_5_1_4_optimum_and_coefficients():
    res = optimise_tau(WP, START, END)
    # thesis: Xi_w = [0, 0.38, 0.51, 0.86, 1] (two decimals)
    np.testing.assert_allclose(res.tau, TAU_THESIS, atol=0.005)
    assert res.cost <= res.initial_cost
    p = solve_path(WP, TAU_THESIS, START, END)
    p1, p2, _ = p.monomial_coefficients()
    # eq. 5.14; the thesis's last entry reads 2.304e3, a transposition of our 2.340e3
    np.testing.assert_allclose(p1[5:], [1.7066e3, -7.2016e3, 1.1699e4, -8.5341e3, 2.3404e3],
                               rtol=2e-4)
    np.testing.assert_allclose(p1[:5], [0, -5, 0, 0, 0], atol=1e-8)
    # eq. 5.15 (printed to 5 significant digits)
    np.testing.assert_allclose(p2, [5, 4, 0, 0, -473.67, 1.2834e3, -911.59, -155.318, 253.19],
                               rtol=2e-4, atol=1e-8)


def test_warm_start_returns_same_optimum_quickly():
    cold = optimise_tau(WP, START, END)
    warm = optimise_tau(WP, START, END, tau0=cold.tau)
    np.testing.assert_allclose(warm.tau, cold.tau, atol=1e-4)
    assert warm.evaluations < cold.evaluations


@pytest.mark.parametrize("seed", range(6))
def test_ordering_always_respected(seed):
    rng = np.random.default_rng(seed)
    wp = random_planar_waypoints(rng)
    for kind in ("polynomial", "piecewise"):
        res = optimise_tau(wp, rest_conditions(), None, kind=kind, min_gap=1e-3)
        assert np.all(np.diff(res.tau) >= 1e-3 - 1e-12)
        assert res.tau[0] == 0 and res.tau[-1] == 1
        assert res.cost <= res.initial_cost + 1e-12


def test_ill_conditioned_polynomial_raises_piecewise_copes():
    rng = np.random.default_rng(0)
    wp = np.vstack([random_planar_waypoints(rng, n_min=10, n_max=10) for _ in range(3)])
    wp = np.cumsum(np.diff(wp, axis=0, prepend=0) * 0 + 1.0, axis=0) + wp * 0  # straightish
    wp[:, 1] = np.sin(np.arange(len(wp)))
    tau = np.linspace(0, 1, len(wp))
    with pytest.raises(PlannerError, match="ill-conditioned") as info:
        solve_path(wp, tau, rest_conditions(), rest_conditions())
    assert info.value.status == "ill_conditioned"
    p = solve_path(wp, tau, rest_conditions(), rest_conditions(), kind="piecewise")
    np.testing.assert_allclose(p(tau), wp, atol=1e-8)
    assert p.condition_numbers.max() < 1e6


def test_bad_inputs():
    with pytest.raises(ValueError, match="strictly increase"):
        solve_path(WP, np.array([0, 0.5, 0.4, 0.8, 1]))
    with pytest.raises(ValueError, match="one value per waypoint"):
        solve_path(WP, np.linspace(0, 1, 4))
    with pytest.raises(ValueError, match="shape"):
        solve_path(WP, TAU_THESIS, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="kind"):
        solve_path(WP, TAU_THESIS, kind="spline")


def test_virtual_conditions_scale_with_lambda():
    cond = np.array([[4.0, -0.8, np.nan], [0, 0, 0], [1, 0, 0], [0, 0, 2]])
    out = virtual_conditions(cond, 2.0)
    np.testing.assert_allclose(out[0, :2], [8.0, -1.6])
    assert np.isnan(out[0, 2])
    assert out[2, 0] == 8.0 and out[3, 2] == 32.0
