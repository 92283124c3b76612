"""Frames: Motive's lab frame (Y-up or Z-up) to the world ENU frame of the virtual scene.

Motive streams in a right-handed frame whose up axis is +Y by default (``up_axis="y"``):
x along the calibration square's short leg, y up, z towards the operator.  With Z-up streaming
(``up_axis="z"``) it is already x, y horizontal and z up.  The conversion to a Z-up lab frame is
the +90 deg rotation about x, ``(x, y, z)_Yup -> (x, -z, y)``; rigid-body orientations, whose
body axes Motive aligns with its own axes when the body is created, are conjugated by the same
rotation so that a body created facing Motive +x comes out as body FLU facing world +x.

The lab frame then maps into the scene with a configured offset: a yaw about the up axis and a
translation, ``p_world = Rz(yaw) p_lab + t`` (the virtual scene need not share the lab's origin).
Quaternions are ``(x, y, z, w)`` throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from common.errors import MocapError

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
UpAxis = Literal["y", "z"]

_S = math.sqrt(0.5)
#: Rotation Motive Y-up -> lab Z-up, +90 deg about x.
Q_YUP_TO_ZUP: Quat = (_S, 0.0, 0.0, _S)


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b`` of ``(x, y, z, w)`` quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def quat_conj(q: Quat) -> Quat:
    """Conjugate (the inverse of a unit quaternion)."""
    return (-q[0], -q[1], -q[2], q[3])


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate vector ``v`` by unit quaternion ``q``."""
    x, y, z, _ = quat_mul(quat_mul(q, (v[0], v[1], v[2], 0.0)), quat_conj(q))
    return (x, y, z)


def quat_from_yaw(yaw_rad: float) -> Quat:
    """Rotation about +z by ``yaw_rad``."""
    return (0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0))


def quat_norm(q: Quat) -> float:
    return math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def yaw_of(q: Quat) -> float:
    """Yaw (rad, about +z, ENU) of a body FLU -> world quaternion."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class LabToWorld:
    """Motive frame -> world ENU.

    Parameters
    ----------
    up_axis
        ``"y"`` (Motive default) or ``"z"``.
    translation_m
        World position of the lab origin (m, ENU).
    yaw_rad
        Rotation of the lab frame about the world up axis (rad).
    """

    up_axis: UpAxis = "y"
    translation_m: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.up_axis not in ("y", "z"):
            raise MocapError(f"up_axis must be 'y' or 'z', got {self.up_axis!r}")
        object.__setattr__(self, "_q_axes", Q_YUP_TO_ZUP if self.up_axis == "y" else
                           (0.0, 0.0, 0.0, 1.0))
        object.__setattr__(self, "_q_yaw", quat_from_yaw(self.yaw_rad))
        object.__setattr__(self, "_q_full", quat_mul(quat_from_yaw(self.yaw_rad),
                                                     self._q_axes))  # type: ignore[attr-defined]

    def position_to_world(self, p: Vec3) -> Vec3:
        """Motive position (m) -> world ENU position (m)."""
        if self.up_axis == "y":
            lab = (p[0], -p[2], p[1])
        else:
            lab = (p[0], p[1], p[2])
        x, y, z = quat_rotate(self._q_yaw, lab)  # type: ignore[attr-defined]
        t = self.translation_m
        return (x + t[0], y + t[1], z + t[2])

    def orientation_to_world(self, q: Quat) -> Quat:
        """Motive body orientation -> body FLU -> world ENU quaternion (unit in, unit out)."""
        qa = self._q_axes  # type: ignore[attr-defined]
        return quat_mul(self._q_full, quat_mul(q, quat_conj(qa)))  # type: ignore[attr-defined]

    def to_world(self, p: Vec3, q: Quat) -> tuple[Vec3, Quat]:
        """Pose in Motive's frame -> pose in world ENU."""
        return self.position_to_world(p), self.orientation_to_world(q)

    def position_from_world(self, p: Vec3) -> Vec3:
        """Inverse of :meth:`position_to_world`."""
        t = self.translation_m
        x, y, z = quat_rotate(quat_conj(self._q_yaw),  # type: ignore[attr-defined]
                              (p[0] - t[0], p[1] - t[1], p[2] - t[2]))
        if self.up_axis == "y":
            return (x, z, -y)
        return (x, y, z)

    def orientation_from_world(self, q: Quat) -> Quat:
        """Inverse of :meth:`orientation_to_world`."""
        qa = self._q_axes  # type: ignore[attr-defined]
        return quat_mul(quat_mul(quat_conj(self._q_full), q), qa)  # type: ignore[attr-defined]

    def from_world(self, p: Vec3, q: Quat) -> tuple[Vec3, Quat]:
        """Pose in world ENU -> pose in Motive's frame (what a Motive stand-in streams)."""
        return self.position_from_world(p), self.orientation_from_world(q)
