"""The empty mocap room: where the emulated drone may fly, and what touching a wall means."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def wall_contact(
    position: npt.ArrayLike, room_size_m: tuple[float, float, float], radius_m: float = 0.3
) -> tuple[np.ndarray, float] | None:
    """Deepest contact of a sphere with the walls and ceiling of the room, or ``None``.

    Parameters
    ----------
    position
        (3,) vehicle position in the lab ENU frame, m.
    room_size_m
        Room extent ``(x, y, height)``, m: walls at ``+-x/2``, ``+-y/2``, ceiling at ``height``
        (the floor is the vehicle model's own ground).
    radius_m
        Vehicle radius, m.

    Returns
    -------
    (normal, depth) or None
        ``normal`` (3,) unit vector pointing from the wall into the room, ``depth`` m (> 0).
    """
    p = np.asarray(position, dtype=float).reshape(3)
    hx, hy, h = room_size_m[0] / 2.0, room_size_m[1] / 2.0, room_size_m[2]
    candidates = (
        (p[0] + radius_m - hx, (-1.0, 0.0, 0.0)),
        (-hx - (p[0] - radius_m), (1.0, 0.0, 0.0)),
        (p[1] + radius_m - hy, (0.0, -1.0, 0.0)),
        (-hy - (p[1] - radius_m), (0.0, 1.0, 0.0)),
        (p[2] + radius_m - h, (0.0, 0.0, -1.0)),
    )
    depth, normal = max(candidates, key=lambda c: c[0])
    if depth <= 0.0:
        return None
    return np.array(normal), float(depth)
