"""Named fields of the packed state and of observation layouts.

The batched simulators keep each member's rigid-body state as one row of ``STATE_SIZE`` floats
(:func:`quadrace_env.dynamics.pack_state`): position ``x`` (m, NED), velocity ``v`` (m/s), the
rotation ``R`` (body FRD to NED, row-major), body rates ``Omega`` (rad/s) and the four rotor
thrusts (N). Code reads a field by name, ``y[:, ROT]``, never by its indices; the compiled
kernels use the offsets (``ROT0``), which numba folds in as constants.

An observation layout is a tuple of ``(name, size)`` pairs (``RACE_OBSERVATION``,
``TRACK_OBSERVATION``); :func:`layout_slices` gives each name its slice of the vector.
"""

from __future__ import annotations

__all__ = ["POS", "VEL", "ROT", "OMEGA", "ROTOR", "POS0", "VEL0", "ROT0", "OMEGA0", "ROTOR0",
           "STATE_SIZE", "layout_slices"]

#: offset of each field in a packed row
POS0, VEL0, ROT0, OMEGA0, ROTOR0 = 0, 3, 6, 15, 18
#: floats in a packed row
STATE_SIZE = 22

POS = slice(POS0, VEL0)
VEL = slice(VEL0, ROT0)
ROT = slice(ROT0, OMEGA0)  # R row-major: R[i, j] at ROT0 + 3 i + j
OMEGA = slice(OMEGA0, ROTOR0)
ROTOR = slice(ROTOR0, STATE_SIZE)


def layout_slices(layout: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    """``{name: slice}`` of an observation layout, in order.

    >>> layout_slices((("position_error", 3), ("base_command", 4)))["base_command"]
    slice(3, 7, None)
    """
    out, start = {}, 0
    for name, size in layout:
        out[name] = slice(start, start + size)
        start += size
    return out
