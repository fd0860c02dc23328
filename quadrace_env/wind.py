"""Wind: a spatially correlated turbulent wind field, a Dryden gust model and aerodynamic drag.

Frames and units: inertial NED, m, s, m/s. The mean wind blows horizontally along the unit
direction ``direction`` (default north, ``+e1``) at ``mean_speed`` m/s.

:class:`TurbulentWindField` (thesis 7.3.3, after Cheynet's windSim)
    The spectral representation method: turbulence components ``u`` (along-wind), ``v``
    (cross-wind, horizontal) and ``w`` (vertical) on a grid of nodes in the plane normal to the
    mean wind, each with a Kaimal one-sided spectrum

        f S_u / u*^2 = 102 n / (1 + 33 n)^(5/3),  f S_v / u*^2 = 17 n / (1 + 9.5 n)^(5/3),
        f S_w / u*^2 = 2.1 n / (1 + 5.3 n)^(5/3),  n = f z / U,

    friction velocity ``u* = kappa U / ln(z / z0)``, and Davenport coherence
    ``coh_jk(f) = exp(-C |r_j - r_k| f / U)`` between nodes. For every frequency the
    cross-spectral matrix is factorised (Cholesky) and random phases from the
    ``np.random.Generator`` give correlated time series by inverse FFT. The field is frozen
    turbulence advected with the mean wind: at time ``t`` and position ``p`` the sample is taken
    at series time ``t - s / U`` (``s`` the along-wind coordinate) and interpolated bilinearly
    across the grid.
:class:`DrydenGust`
    MIL-HDBK-1797 low-altitude Dryden intensities and length scales (``sigma_w = 0.1 W20``,
    ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``, ``L_u = L_v = h / (0.177 +
    0.000823 h)^1.2``, ``L_w = h``, h in ft) with the Dryden shaping filters (first order for
    ``u``, second order for ``v, w``), exactly discretised: a cheap, position-independent
    alternative to the field.
:func:`drag_force`
    Eq. 7.41 per axis: ``D_a = -1/2 rho C_d A (v_a - v_w,a)|v_a - v_w,a|`` (rho = 1.225 kg/m^3,
    C_d = 0.5, A = 0.202 m^2 by default).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from quadrace_env.kernels import BatchKernel

__all__ = [
    "drag_force",
    "kaimal_spectrum",
    "TurbulentWindField",
    "WindFieldBank",
    "DrydenGust",
    "DragParameters",
]

KAPPA = 0.4  # von Karman constant
_KAIMAL = {"u": (102.0, 33.0), "v": (17.0, 9.5), "w": (2.1, 5.3)}


@dataclass(frozen=True)
class DragParameters:
    """Quadratic drag of eq. 7.41: air density (kg/m^3), drag coefficient, area (m^2)."""

    rho: float = 1.225
    cd: float = 0.5
    area: float = 0.202


def drag_force(vel: np.ndarray, wind: np.ndarray, params: DragParameters = DragParameters()
               ) -> np.ndarray:
    """Per-axis quadratic drag (eq. 7.41) on a vehicle at ``vel`` in wind ``wind`` (N)."""
    rel = np.asarray(vel) - np.asarray(wind)
    return -0.5 * params.rho * params.cd * params.area * rel * np.abs(rel)


def kaimal_spectrum(f: np.ndarray, component: str, *, mean_speed: float, height: float,
                    u_star: float) -> np.ndarray:
    """One-sided Kaimal spectrum ``S(f)`` (m^2/s^2/Hz) of ``component`` in ``u, v, w``."""
    a, b = _KAIMAL[component]
    n = f * height / mean_speed
    return u_star**2 * a * n / (1.0 + b * n) ** (5.0 / 3.0) / np.maximum(f, 1e-12)


#: frequencies per block of :class:`TurbulentWindField`'s coherence factorisation
_FREQ_BLOCK = 256


def _draw_series(fields: list, rng: np.random.Generator) -> None:
    """Draw the series of ``fields`` (same geometry, drawn as that many constructor calls).

    Per field, in turn, the random phases of u, v and w are drawn from ``rng`` (what the
    constructor draws, in its order); then per component the coherence is factorised per
    frequency, in blocks of :data:`_FREQ_BLOCK` frequencies (no (frequencies, nodes, nodes)
    array per component: 120 MB at the defaults), once for every field, and each field's phases
    are mixed by it in place.
    """
    f0 = fields[0]
    freqs, dist, n_t = f0.freqs, f0._dist, f0.n_t
    n_pts = dist.shape[0]
    mixed = [[np.exp(2j * np.pi * rng.random((len(freqs), n_pts))) for _ in "uvw"]
             for _ in fields]
    ridge = 1e-10 * np.eye(n_pts)[None]
    for c, c_decay in enumerate(f0._coherence_decay):
        for a in range(0, len(freqs), _FREQ_BLOCK):
            f = freqs[a:a + _FREQ_BLOCK]
            coh = np.exp(-c_decay * dist[None] * f[:, None, None] / f0.mean_speed)
            chol = np.linalg.cholesky(coh + ridge)
            for m in mixed:
                m[c][a:a + _FREQ_BLOCK] = (chol @ m[c][a:a + _FREQ_BLOCK, :, None])[..., 0]
    # amplitude so that the one-sided PSD of the series is S(f): |X_k| = sqrt(S df / 2) N
    df = freqs[1] - freqs[0] if len(freqs) > 1 else 1.0 / (n_t * f0.dt)
    nodes = len(f0.grid)
    for field, m in zip(fields, mixed, strict=True):
        series = []
        for c, comp in enumerate("uvw"):
            s = kaimal_spectrum(freqs, comp, mean_speed=f0.mean_speed, height=f0.height,
                                u_star=f0.u_star)
            amp = np.sqrt(s * df / 2.0)[:, None] * m[c]
            spec = np.zeros((n_t // 2 + 1, n_pts), dtype=complex)
            spec[1:] = amp * n_t
            x = np.fft.irfft(spec, n=n_t, axis=0)
            series.append(x.reshape(n_t, nodes, nodes))
        field.series = np.stack(series, axis=-1)  # (T, ny, nz, 3) turbulence u, v, w
        field._bank = field.series[None]


class TurbulentWindField:
    """Frozen, spatially correlated turbulence around a mean wind (see module docstring).

    Args:
        mean_speed: U, m/s (> 0).
        rng: the generator all randomness comes from.
        direction: mean-wind direction (horizontal, NED), normalised.
        height: reference height above ground for the spectra, m.
        roughness: surface roughness z0, m.
        extent: half-size of the node grid across the wind (m); positions beyond are clamped.
        nodes: nodes per grid side.
        duration: length of the generated series, s (the series repeats beyond it).
        dt: series time step, s.
        coherence_decay: Davenport ``C`` (per component, u v w).
    """

    def __init__(self, mean_speed: float, *, rng: np.random.Generator,
                 direction: tuple[float, float, float] = (1.0, 0.0, 0.0), height: float = 10.0,
                 roughness: float = 0.03, extent: float = 15.0, nodes: int = 7,
                 duration: float = 120.0, dt: float = 0.05,
                 coherence_decay: tuple[float, float, float] = (10.0, 6.5, 3.0),
                 _defer: bool = False):
        if not mean_speed > 0:
            raise ValueError(f"mean_speed must be > 0 m/s (got {mean_speed})")
        if nodes < 2 or extent <= 0 or duration <= 0 or dt <= 0:
            raise ValueError("nodes >= 2 and extent, duration, dt > 0 are required")
        d = np.asarray(direction, dtype=float).copy()
        d[2] = 0.0
        if np.linalg.norm(d) == 0:
            raise ValueError("direction must have a horizontal component")
        self.mean_speed = float(mean_speed)
        self.e_u = d / np.linalg.norm(d)
        self.e_v = np.array([-self.e_u[1], self.e_u[0], 0.0])
        self.e_w = np.array([0.0, 0.0, -1.0])  # up
        self.height = height
        self.u_star = KAPPA * mean_speed / np.log(height / roughness)
        self.dt = dt
        self.n_t = int(2 ** np.ceil(np.log2(duration / dt)))
        self.grid = np.linspace(-extent, extent, nodes)
        gy, gz = np.meshgrid(self.grid, self.grid, indexing="ij")
        pts = np.stack([gy.ravel(), gz.ravel()], axis=-1)
        dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
        freqs = np.fft.rfftfreq(self.n_t, dt)[1:]
        self.freqs = freqs
        self._dist = dist
        self._coherence_decay = tuple(coherence_decay)
        if not _defer:
            _draw_series([self], rng)

    @classmethod
    def draw(cls, size: int, mean_speed: float, *, rng: np.random.Generator,
             **kw) -> list[TurbulentWindField]:
        """``size`` fields drawn from ``rng`` in turn, equal to ``size`` constructor calls.

        The coherence factors depend on the geometry alone, not on the draw, so they are
        computed once for all ``size`` fields (the constructor's main cost).
        """
        fields = [cls(mean_speed, rng=rng, _defer=True, **kw) for _ in range(size)]
        _draw_series(fields, rng)
        return fields

    def target_std(self) -> np.ndarray:
        """Standard deviations implied by the spectra over the resolved band (m/s)."""
        df = self.freqs[1] - self.freqs[0]
        return np.array([np.sqrt(np.sum(kaimal_spectrum(self.freqs, c, mean_speed=self.mean_speed,
                                                        height=self.height,
                                                        u_star=self.u_star)) * df)
                         for c in "uvw"])

    def turbulence(self, t: float, pos: np.ndarray) -> np.ndarray:
        """``(..., 3)`` turbulence ``[u, v, w]`` at time ``t`` and positions ``pos`` (NED)."""
        return _sample(self._bank, 0, t, np.asarray(pos, dtype=float), self)

    def velocity(self, t: float, pos: np.ndarray) -> np.ndarray:
        """Total wind velocity (mean + turbulence) in NED, m/s, ``(..., 3)``."""
        turb = self.turbulence(t, pos)
        return ((self.mean_speed + turb[..., 0:1]) * self.e_u + turb[..., 1:2] * self.e_v
                + turb[..., 2:3] * self.e_w)


@njit(cache=True)
def _grid_cell(x, g0, dg, n):  # pragma: no cover - compiled
    """Cell index and fraction of ``x`` on the uniform grid ``g0 + dg * [0, n)`` (clamped)."""
    u = (min(max(x, g0), g0 + dg * (n - 1)) - g0) / dg
    j = min(int(np.floor(u)), n - 2)
    return j, u - j


@njit(cache=True, inline="always")
def sample_point(bank, k, tb, p0, p1, p2, e_u, e_v, e_w, speed, dt, n_t, g0, dg, n_g, o
               ):  # pragma: no cover - compiled
    """Realisation ``k`` of ``bank`` at series time ``tb`` and position ``p`` into ``o`` (3,)."""
    along = p0 * e_u[0] + p1 * e_u[1] + p2 * e_u[2]
    cy = p0 * e_v[0] + p1 * e_v[1] + p2 * e_v[2]
    up = p0 * e_w[0] + p1 * e_w[1] + p2 * e_w[2]
    tt = (tb - along / speed) / dt
    f0 = np.floor(tt)
    ft = tt - f0
    i0 = int(f0) % n_t
    i1 = (i0 + 1) % n_t
    jy, fy = _grid_cell(cy, g0, dg, n_g)
    jz, fz = _grid_cell(up, g0, dg, n_g)
    for c in range(3):
        acc = 0.0
        for it, wt in ((i0, 1.0 - ft), (i1, ft)):
            acc += wt * ((1.0 - fy) * ((1.0 - fz) * bank[k, it, jy, jz, c]
                                       + fz * bank[k, it, jy, jz + 1, c])
                         + fy * ((1.0 - fz) * bank[k, it, jy + 1, jz, c]
                                 + fz * bank[k, it, jy + 1, jz + 1, c]))
        o[c] = acc


@njit(cache=True, inline="always")
def _sample_member(b, bank, member, t, pos, e_u, e_v, e_w, speed, dt, n_t, g0, dg, n_g, out
                   ):  # pragma: no cover - compiled
    sample_point(bank, member[b], t[b], pos[b, 0], pos[b, 1], pos[b, 2], e_u, e_v, e_w, speed,
                 dt, n_t, g0, dg, n_g, out[b])


@njit(cache=True)
def _sample_serial(bank, member, t, pos, e_u, e_v, e_w, speed, dt, n_t, g0, dg, n_g
                   ):  # pragma: no cover - compiled
    out = np.empty((pos.shape[0], 3))
    for b in range(pos.shape[0]):
        _sample_member(b, bank, member, t, pos, e_u, e_v, e_w, speed, dt, n_t, g0, dg, n_g, out)
    return out


@njit(cache=True, parallel=True)
def _sample_parallel(bank, member, t, pos, e_u, e_v, e_w, speed, dt, n_t, g0, dg, n_g
                     ):  # pragma: no cover - compiled
    out = np.empty((pos.shape[0], 3))
    for b in prange(pos.shape[0]):
        _sample_member(b, bank, member, t, pos, e_u, e_v, e_w, speed, dt, n_t, g0, dg, n_g, out)
    return out


_SAMPLE = BatchKernel("wind.sample", _sample_serial, _sample_parallel)


def _sample(bank: np.ndarray, member, t, pos: np.ndarray, field: TurbulentWindField
            ) -> np.ndarray:
    """Trilinear (time, cross-wind, vertical) sample of ``bank[member]`` (``(K, T, ny, nz, 3)``).

    ``member`` and ``t`` broadcast against the leading shape of ``pos`` (``(..., 3)``);
    compiled, as this is most of a large batch's step time in numpy.
    """
    pos = np.asarray(pos, dtype=float)
    lead = pos.shape[:-1]
    flat = np.ascontiguousarray(pos.reshape(-1, 3))
    n = flat.shape[0]
    tt = np.ascontiguousarray(np.broadcast_to(np.asarray(t, dtype=float), lead).reshape(n))
    mm = np.ascontiguousarray(np.broadcast_to(np.asarray(member, dtype=np.int64), lead).reshape(n))
    g = field.grid
    out = _SAMPLE.select(n)(bank, mm, tt, flat, field.e_u, field.e_v, field.e_w,
                            float(field.mean_speed), float(field.dt), int(field.n_t),
                            float(g[0]), float(g[1] - g[0]), len(g))
    return out.reshape(lead + (3,))


#: the banks drawn in this process (WindFieldBank), by their arguments; at most _MAX_BANKS
_BANKS: dict[tuple, tuple] = {}
_MAX_BANKS = 4


class WindFieldBank:
    """``size`` independent :class:`TurbulentWindField` realisations sampled by many vehicles.

    A batch of thousands of vehicles cannot each own a field (megabytes apiece), and drawing a
    field costs a quarter of a second or more, too slow for an environment's ``reset``. The bank draws
    ``size`` fields once from ``rng``; each vehicle then samples realisation ``index`` from time
    ``offset`` on, at its own mean speed ``U_i``. A different speed is exact for the Kaimal
    family by Taylor's frozen-turbulence scaling: with ``s = U_i / U_0``,
    ``u_i(t) = s u_0(s t)`` has ``f S_i(f) / u*_i^2 = F(f z / U_i)`` and the Davenport
    coherence at ``f`` for ``U_i`` equals the one at ``f / s`` for ``U_0``. So the member's wind
    is ``s V_index(s t + offset, p)``.

    Args:
        mean_speed: reference speed ``U_0`` of the drawn fields, m/s.
        size: number of realisations (> 0).
        rng: the generator the fields are drawn from.
        **field_kw: passed to :class:`TurbulentWindField` (direction, grid, duration, ...).
    """

    def __init__(self, mean_speed: float, *, size: int, rng: np.random.Generator, **field_kw):
        if size < 1:
            raise ValueError(f"wind bank size must be >= 1 (got {size})")
        # a bank is a function of its arguments and the generator's state: drawn once per
        # process (seconds at the defaults), then shared read-only, the generator left in the
        # state the draw leaves it in
        key = (float(mean_speed), int(size), repr(rng.bit_generator.state),
               repr(sorted(field_kw.items())))
        drawn = _BANKS.get(key)
        if drawn is None:
            fields = TurbulentWindField.draw(size, mean_speed, rng=rng, **field_kw)
            series = np.stack([f.series for f in fields])  # (K, T, ny, nz, 3)
            series.flags.writeable = False
            drawn = (fields[0], series, rng.bit_generator.state)
            while len(_BANKS) >= _MAX_BANKS:
                _BANKS.pop(next(iter(_BANKS)))
            _BANKS[key] = drawn
        else:
            rng.bit_generator.state = drawn[2]
        self.field, self.series = drawn[0], drawn[1]
        self.size = size
        self.mean_speed = float(mean_speed)
        self.period = self.field.n_t * self.field.dt

    def velocity(self, t, pos: np.ndarray, *, index: np.ndarray, scale: np.ndarray,
                 offset: np.ndarray) -> np.ndarray:
        """``B + (3,)`` wind (m/s) for members at ``pos`` (``B + (3,)``) and times ``t`` (``B``).

        ``index`` (int), ``scale`` (``U_i / U_0``) and ``offset`` (s) are ``B``-shaped.
        """
        f = self.field
        s = np.asarray(scale, dtype=float)
        turb = _sample(self.series, index, s * np.asarray(t, dtype=float) + offset,
                       np.asarray(pos, dtype=float), f)
        return s[..., None] * ((f.mean_speed + turb[..., 0:1]) * f.e_u + turb[..., 1:2] * f.e_v
                               + turb[..., 2:3] * f.e_w)


class DrydenGust:
    """MIL-HDBK-1797 low-altitude Dryden gusts (u, v, w along-wind, cross, vertical), batched.

    Shaping filters (``tau = L / V``): ``H_u(s) ~ 1 / (1 + tau_u s)`` and
    ``H_{v,w}(s) ~ (1 + sqrt(3) tau s) / (1 + tau s)^2``, each scaled so that its stationary
    standard deviation is the Dryden intensity. The filters are discretised exactly for the
    step ``dt`` (Van Loan's method for the noise covariance), so the gust statistics do not
    depend on the step.

    Args:
        mean_speed: wind speed at 20 ft (W20), m/s.
        altitude: height above ground, m (10 ft ... 1000 ft model range, clamped).
        airspeed: vehicle airspeed used by the filters, m/s (> 0).
        batch_shape: leading shape of the gust state.
        rng: the generator all randomness comes from.
        direction: mean-wind direction (horizontal, NED).
    """

    def __init__(self, mean_speed: float, *, rng: np.random.Generator, altitude: float = 5.0,
                 airspeed: float = 5.0, batch_shape: tuple[int, ...] = (),
                 direction: tuple[float, float, float] = (1.0, 0.0, 0.0)):
        if not mean_speed >= 0 or not airspeed > 0:
            raise ValueError("mean_speed must be >= 0 and airspeed > 0 (m/s)")
        ft = 3.28084
        h = np.clip(altitude * ft, 10.0, 1000.0)
        self.sigma_w = 0.1 * mean_speed
        self.sigma_u = self.sigma_v = self.sigma_w / (0.177 + 0.000823 * h) ** 0.4
        self.length_u = self.length_v = h / (0.177 + 0.000823 * h) ** 1.2 / ft  # m
        self.length_w = h / ft
        self.airspeed = airspeed
        self.mean_speed = mean_speed
        d = np.asarray(direction, dtype=float).copy()
        d[2] = 0
        self.e_u = d / np.linalg.norm(d)
        self.e_v = np.array([-self.e_u[1], self.e_u[0], 0.0])
        self.rng = rng
        self.batch_shape = batch_shape
        self._filters = [self._filter(self.sigma_u, self.length_u, second_order=False),
                         self._filter(self.sigma_v, self.length_v, second_order=True),
                         self._filter(self.sigma_w, self.length_w, second_order=True)]
        self.states = [np.zeros(batch_shape + (len(f[0]),)) for f in self._filters]
        self.gust = np.zeros(batch_shape + (3,))
        self._cache: dict = {}

    def _filter(self, sigma: float, length: float, *, second_order: bool):
        """Continuous ``(A, B, C)`` with stationary output std ``sigma``."""
        from scipy.linalg import solve_continuous_lyapunov

        tau = length / self.airspeed
        if second_order:  # (1 + sqrt3 tau s) / (1 + tau s)^2 in controllable form
            a = np.array([[0.0, 1.0], [-1.0 / tau**2, -2.0 / tau]])
            b = np.array([[0.0], [1.0]])
            c = np.array([[1.0 / tau**2, np.sqrt(3.0) / tau]])
        else:
            a = np.array([[-1.0 / tau]])
            b = np.array([[1.0]])
            c = np.array([[1.0 / tau]])
        p = solve_continuous_lyapunov(a, -b @ b.T)
        var = (c @ p @ c.T).item()
        scale = sigma / np.sqrt(var) if var > 0 and sigma > 0 else 0.0
        return a, b, c * scale

    def _discrete(self, k: int, dt: float):
        key = (k, dt)
        if key not in self._cache:
            from scipy.linalg import expm

            a, b, _ = self._filters[k]
            n = len(a)
            big = np.zeros((2 * n, 2 * n))
            big[:n, :n] = -a
            big[:n, n:] = b @ b.T
            big[n:, n:] = a.T
            e = expm(big * dt)
            phi = e[n:, n:].T
            q = phi @ e[:n, n:]
            q = 0.5 * (q + q.T)
            chol = np.linalg.cholesky(q + 1e-18 * np.eye(n))
            self._cache[key] = (phi, chol)
        return self._cache[key]

    def step(self, dt: float) -> np.ndarray:
        """Advance the shaping filters by ``dt`` and return the gust ``B + (3,)`` (m/s)."""
        out = []
        for k, (_, _, c) in enumerate(self._filters):
            phi, chol = self._discrete(k, dt)
            noise = self.rng.standard_normal(self.states[k].shape)
            self.states[k] = self.states[k] @ phi.T + noise @ chol.T
            out.append(self.states[k] @ c[0])
        self.gust = np.stack(out, axis=-1)
        return self.gust

    def velocity(self) -> np.ndarray:
        """Mean + current gust, NED, m/s."""
        g = self.gust
        return ((self.mean_speed + g[..., 0:1]) * self.e_u + g[..., 1:2] * self.e_v
                + g[..., 2:3] * np.array([0.0, 0.0, -1.0]))
