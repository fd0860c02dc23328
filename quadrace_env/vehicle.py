"""Vehicle and rotor-layout parameters, loaded once from TOML into frozen dataclasses.

Frames and units: SI throughout; the body frame is FRD (``b1`` forward, ``b2`` right, ``b3``
down) and each rotor produces a thrust ``f_i >= 0`` along ``-b3`` (thesis 2.1.1). A rotor at body
position ``(x_i, y_i, 0)`` therefore contributes the moment ``r_i x (-f_i e3) = (-y_i f_i, x_i f_i,
0)`` plus the reaction yaw moment ``s_i c_kf f_i``. The allocation matrix ``L`` (eq. 7.17) maps
rotor thrusts to ``[f, M1, M2, M3]`` and is built from the positions and yaw signs, so any
four-rotor layout works; for the thesis layouts it equals eqs. 7.19, 7.21 and 7.23.

Example:
    >>> from quadrace_env.vehicle import load_vehicle
    >>> v = load_vehicle("cross")
    >>> round(v.hover_thrust, 4)
    10.6439
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Layout", "Vehicle", "load_layouts", "load_vehicle", "LAYOUT_NAMES"]

_DATA = resources.files("quadrace_env") / "data"
_VEHICLE_KEYS = {
    "name",
    "mass",
    "gravity",
    "inertia",
    "torque_coefficient",
    "thrust_min",
    "thrust_max",
    "motor_time_constant",
    "propeller_radius",
}
_LAYOUT_KEYS = {"description", "rotor_positions", "yaw_signs"}


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Layout:
    """A rotor layout.

    Attributes:
        name: layout name (``standard``, ``cross``, ``h-shape`` or a user name).
        rotor_positions: ``(4, 2)`` rotor hub positions ``[x, y]`` in the body frame, m.
        yaw_signs: ``(4,)`` in ``{-1, +1}``; rotor ``i`` adds ``yaw_signs[i] * c_kf * f_i`` to M3.
        description: free text.
    """

    name: str
    rotor_positions: np.ndarray
    yaw_signs: np.ndarray
    description: str = ""

    def __post_init__(self) -> None:
        pos = np.asarray(self.rotor_positions, dtype=float)
        signs = np.asarray(self.yaw_signs, dtype=float)
        if pos.shape != (4, 2):
            raise ValueError(
                f"layout {self.name!r}: rotor_positions must be 4 rows of [x, y] (got shape "
                f"{pos.shape}); QuadRace models quadrotors"
            )
        if not np.all(np.isfinite(pos)):
            raise ValueError(f"layout {self.name!r}: rotor_positions must be finite")
        if signs.shape != (4,) or not np.all(np.isin(signs, (-1.0, 1.0))):
            raise ValueError(
                f"layout {self.name!r}: yaw_signs must be 4 values, each -1 or +1 (got {signs})"
            )
        object.__setattr__(self, "rotor_positions", _frozen(pos))
        object.__setattr__(self, "yaw_signs", _frozen(signs))

    @property
    def arm_lengths(self) -> np.ndarray:
        """``(4,)`` distance of each rotor hub from the centre of mass, m."""
        return np.linalg.norm(self.rotor_positions, axis=1)

    @property
    def total_arm_length(self) -> float:
        """Sum of the rotor distances, eq. 2.8 (m)."""
        return float(self.arm_lengths.sum())


@dataclass(frozen=True, eq=False)
class Vehicle:
    """Rigid-body quadrotor parameters plus derived quantities.

    Attributes:
        layout: the rotor layout.
        mass: kg, > 0.
        gravity: m/s^2, > 0 (acts along +e3 in NED).
        inertia: ``(3, 3)`` symmetric positive-definite inertia about the centre of mass, kg m^2.
        torque_coefficient: ``c_kf`` in m (yaw moment per newton of thrust), > 0.
        thrust_min: lowest rotor thrust, N, >= 0.
        thrust_max: highest rotor thrust, N, > thrust_min.
        motor_time_constant: s, >= 0; first-order lag from commanded to actual rotor thrust.
        propeller_radius: m, >= 0; only used for the clearance ``d_max``.
        name: vehicle name.

    Derived (computed once in ``__post_init__``):
        inertia_inv: ``(3, 3)``.
        allocation: ``(4, 4)`` ``L`` with ``[f, M] = L @ thrusts`` (eq. 7.17).
        allocation_inv: ``(4, 4)`` ``L^-1`` (the mixer).
        hover_thrust: ``m g / 4`` per rotor, N.
        d_max: largest distance from the centre of mass to a rotor tip, m (2.2.2).
    """

    layout: Layout
    mass: float = 4.34
    gravity: float = 9.81
    inertia: np.ndarray = field(default_factory=lambda: np.diag([0.0820, 0.0845, 0.1377]))
    torque_coefficient: float = 8.004e-4
    thrust_min: float = 0.0
    thrust_max: float = 12.0
    motor_time_constant: float = 0.0
    propeller_radius: float = 0.127
    name: str = "vehicle"
    inertia_inv: np.ndarray = field(init=False, repr=False)
    allocation: np.ndarray = field(init=False, repr=False)
    allocation_inv: np.ndarray = field(init=False, repr=False)
    hover_thrust: float = field(init=False)
    d_max: float = field(init=False)

    def __post_init__(self) -> None:
        for key in ("mass", "gravity", "torque_coefficient"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"vehicle {key} must be a finite number > 0 (got {value})")
        if not (math.isfinite(self.thrust_min) and self.thrust_min >= 0):
            raise ValueError(f"vehicle thrust_min must be >= 0 N (got {self.thrust_min})")
        if not (math.isfinite(self.thrust_max) and self.thrust_max > self.thrust_min):
            raise ValueError(
                f"vehicle thrust_max must exceed thrust_min={self.thrust_min} N "
                f"(got {self.thrust_max})"
            )
        for key in ("motor_time_constant", "propeller_radius"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"vehicle {key} must be >= 0 (got {value})")
        inertia = np.asarray(self.inertia, dtype=float)
        if inertia.shape == (3,):
            inertia = np.diag(inertia)
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise ValueError(
                "vehicle inertia must be 3 diagonal values or a 3x3 matrix in kg m^2 "
                f"(got shape {inertia.shape})"
            )
        if not np.allclose(inertia, inertia.T) or np.any(np.linalg.eigvalsh(inertia) <= 0):
            raise ValueError(
                "vehicle inertia must be symmetric positive definite (every principal moment > 0)"
            )
        object.__setattr__(self, "inertia", _frozen(inertia))
        object.__setattr__(self, "inertia_inv", _frozen(np.linalg.inv(inertia)))

        alloc = allocation_matrix(
            self.layout.rotor_positions, self.layout.yaw_signs, self.torque_coefficient
        )
        det = np.linalg.det(alloc)
        scale = np.prod(np.linalg.norm(alloc, axis=1))
        if abs(det) <= 1e-12 * scale:
            raise ValueError(
                f"layout {self.layout.name!r}: allocation matrix is singular (det = {det:.3e}); "
                "rotor positions must span roll and pitch and yaw_signs must not all be equal"
            )
        object.__setattr__(self, "allocation", _frozen(alloc))
        object.__setattr__(self, "allocation_inv", _frozen(np.linalg.inv(alloc)))
        object.__setattr__(self, "hover_thrust", self.mass * self.gravity / 4.0)
        object.__setattr__(
            self, "d_max", float(self.layout.arm_lengths.max() + self.propeller_radius)
        )

    @property
    def hover_fraction(self) -> float:
        """Hover thrust as a fraction of the maximum rotor thrust (0.89 for the thesis vehicle)."""
        return self.hover_thrust / self.thrust_max

    def replace(self, **changes: Any) -> Vehicle:
        """A copy with some parameters changed (e.g. for domain randomisation)."""
        init = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        unknown = set(changes) - set(init)
        if unknown:
            raise ValueError(f"unknown vehicle field(s) {sorted(unknown)}; allowed: {sorted(init)}")
        init.update(changes)
        return Vehicle(**init)

    def with_rotor_limit(self, limit: float, what: str = "rotor limit") -> Vehicle:
        """A copy whose rotors give at most ``limit`` N: a planning cap below the real rotors.

        ``ValueError`` naming ``what`` (an option, a field) unless ``hover_thrust < limit <=
        thrust_max``: at or below hover the vehicle cannot hold its height.
        """
        limit = float(limit)
        if not (math.isfinite(limit) and self.hover_thrust < limit <= self.thrust_max):
            raise ValueError(f"{what} {limit:g} N: give a rotor limit above the hover thrust "
                             f"{self.hover_thrust:.3f} N and at most the vehicle's "
                             f"{self.thrust_max:g} N")
        return self.replace(thrust_max=limit)

    def wrench(self, thrusts: np.ndarray) -> np.ndarray:
        """``[f, M1, M2, M3]`` (``(..., 4)``) from rotor thrusts ``(..., 4)``."""
        return np.asarray(thrusts, dtype=float) @ self.allocation.T

    def rotor_thrusts(self, wrench: np.ndarray) -> np.ndarray:
        """Rotor thrusts ``(..., 4)`` from ``[f, M1, M2, M3]`` (eq. 7.17), unsaturated."""
        return np.asarray(wrench, dtype=float) @ self.allocation_inv.T


def allocation_matrix(
    rotor_positions: np.ndarray, yaw_signs: np.ndarray, torque_coefficient: float
) -> np.ndarray:
    """Allocation ``L`` (eq. 7.17) from rotor positions ``(4, 2)`` and yaw signs ``(4,)``.

    Rows: total thrust ``f = sum f_i``; roll ``M1 = -sum y_i f_i``; pitch ``M2 = sum x_i f_i``;
    yaw ``M3 = c_kf sum s_i f_i`` (thrust along ``-b3`` at ``(x_i, y_i, 0)``).
    """
    pos = np.asarray(rotor_positions, dtype=float)
    signs = np.asarray(yaw_signs, dtype=float)
    return np.stack(
        [np.ones(len(pos)), -pos[:, 1], pos[:, 0], torque_coefficient * signs], axis=0
    )


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = set(table) - allowed
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")


def load_layouts(path: str | Path | None = None) -> dict[str, Layout]:
    """All layouts of a layouts TOML file (default: the shipped thesis layouts)."""
    src = Path(path) if path is not None else _DATA / "layouts.toml"
    with src.open("rb") as fh:
        data = tomllib.load(fh)
    layouts = {}
    for name, table in data.items():
        where = f"{src} [{name}]"
        _check_keys(table, _LAYOUT_KEYS, where)
        for key in ("rotor_positions", "yaw_signs"):
            if key not in table:
                raise ValueError(f"{where}: missing required key {key!r}")
        try:
            layouts[name] = Layout(
                name=name,
                rotor_positions=np.asarray(table["rotor_positions"], dtype=float),
                yaw_signs=np.asarray(table["yaw_signs"], dtype=float),
                description=str(table.get("description", "")),
            )
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{where}: {exc}") from exc
    return layouts


LAYOUT_NAMES: tuple[str, ...] = tuple(load_layouts())


def load_vehicle(
    layout: str | Layout = "standard",
    *,
    path: str | Path | None = None,
    layouts_path: str | Path | None = None,
    **overrides: Any,
) -> Vehicle:
    """Load the vehicle TOML (default: the thesis vehicle) with a named layout.

    Args:
        layout: a layout name from the layouts file, or a :class:`Layout`.
        path: vehicle TOML file; default the shipped ``data/vehicle.toml``.
        layouts_path: layouts TOML file; default the shipped ``data/layouts.toml``.
        **overrides: vehicle fields to replace (``mass=5.0``, ``thrust_max=10.0`` ...).

    Raises:
        ValueError: unknown layout name, unknown key, or an invalid parameter (named).
    """
    if isinstance(layout, Layout):
        lay = layout
    else:
        layouts = load_layouts(layouts_path)
        if layout not in layouts:
            raise ValueError(f"unknown layout {layout!r}; choose one of {sorted(layouts)}")
        lay = layouts[layout]
    src = Path(path) if path is not None else _DATA / "vehicle.toml"
    with src.open("rb") as fh:
        data = tomllib.load(fh)
    table = dict(data.get("vehicle", {}))
    _check_keys(data, {"vehicle"}, str(src))
    _check_keys(table, _VEHICLE_KEYS, f"{src} [vehicle]")
    unknown = set(overrides) - (_VEHICLE_KEYS - {"name"}) - {"name"}
    if unknown:
        raise ValueError(f"unknown vehicle field(s) {sorted(unknown)}; allowed: {sorted(_VEHICLE_KEYS)}")
    table.update(overrides)
    return Vehicle(layout=lay, **table)
