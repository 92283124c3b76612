"""Typed messages exchanged between services (the contract of DESIGN.md).

Every message is a pydantic v2 model deriving from :class:`Message`: it carries ``stamp`` (seconds
on the session clock: sim time in simulated profiles, wall time otherwise) and ``schema_version``.
Validation is strict about what can hurt a robot: every number finite, quaternions unit length
(within 1e-3, then normalised), arrays of the declared dtype and shape.

Frames and units: world frame ENU (x east, y north, z up), metres, seconds, radians, quaternions
``(x, y, z, w)``.  Sensor-frame data (``Scan.points``) is in the sensor's own FLU frame.

Arrays built in Python are cast to the declared dtype; arrays that arrive on the wire (decoded
with ``context={"wire": True}``, see :mod:`common.codec`) must already have it.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    ValidationInfo,
    WrapValidator,
    field_validator,
)

#: Wire schema of every message.  2: ``Scan.times_s`` (per-point time) and the sensor's
#: sweep motion, ``Pose.health``; version-1 payloads are refused with a DecodeError.
SCHEMA_VERSION = 2

#: Tolerance on |q| - 1 before a quaternion is rejected.
QUAT_TOLERANCE = 1e-3


# --------------------------------------------------------------------------- array fields


class _ArraySpec:
    """Validator for a numpy field: dtype, shape (``None`` = any length), finiteness."""

    def __init__(self, dtype: str, shape: tuple[int | None, ...], finite: bool = True) -> None:
        self.dtype = np.dtype(dtype)
        self.shape = shape
        self.finite = finite

    def __call__(self, value: Any, handler: Any, info: ValidationInfo) -> np.ndarray:
        wire = bool(info.context and info.context.get("wire"))
        if wire:
            if not isinstance(value, np.ndarray):
                raise ValueError(f"expected an array of {self.dtype}, got {type(value).__name__}")
            if value.dtype != self.dtype:
                raise ValueError(f"array dtype is {value.dtype}, expected {self.dtype}")
            arr = value
        else:
            try:
                arr = np.asarray(value, dtype=self.dtype)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"cannot convert to an array of {self.dtype}: {exc}") from exc
        if arr.ndim != len(self.shape) or any(
            want is not None and got != want for got, want in zip(arr.shape, self.shape)
        ):
            want = "(" + ", ".join("N" if s is None else str(s) for s in self.shape) + ")"
            raise ValueError(f"array shape is {arr.shape}, expected {want}")
        if self.finite and arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise ValueError(f"array has {bad} non-finite value(s) (NaN or inf)")
        if not arr.flags.c_contiguous:
            arr = np.ascontiguousarray(arr)
        return arr


def _array(dtype: str, *shape: int | None) -> Any:
    return Annotated[
        npt.NDArray[Any],
        WrapValidator(_ArraySpec(dtype, tuple(shape))),
        PlainSerializer(lambda a: a, return_type=Any),
    ]


Points3f = _array("float32", None, 3)
Points3d = _array("float64", None, 3)
Int8Array = _array("int8", None)
UInt8Array = _array("uint8", None)
Float32Array = _array("float32", None)
Float64Array = _array("float64", None)
#: Timed poses, rows ``[t, x, y, z, qx, qy, qz, qw]`` (s, m, unit quaternion).
PoseRows = _array("float64", None, 8)


def _finite(v: float, name: str = "value") -> float:
    if not math.isfinite(v):
        raise ValueError(f"{name} is not finite ({v})")
    return v


FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
Quat = tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat]


def _unit_quat(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    n = math.sqrt(sum(c * c for c in q))
    if abs(n - 1.0) > QUAT_TOLERANCE:
        raise ValueError(
            f"quaternion (x, y, z, w)={tuple(round(c, 6) for c in q)} is not unit length "
            f"(|q|={n:.6f}, tolerance {QUAT_TOLERANCE})"
        )
    if abs(n - 1.0) < 1e-9:
        # Already unit: leave the bits alone so encode/decode round trips are exact.
        return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


# --------------------------------------------------------------------------- base


class Message(BaseModel):
    """Base of every bus message: a ``stamp`` and a ``schema_version``."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, frozen=False)

    #: Registry of message classes by their wire name, filled by ``__init_subclass__``.
    registry: ClassVar[dict[str, type[Message]]] = {}

    stamp: FiniteFloat = Field(description="seconds on the session clock")
    schema_version: int = SCHEMA_VERSION

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        Message.registry[cls.__name__] = cls

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"unknown schema version {v} (this build speaks {SCHEMA_VERSION})")
        return v

    def __eq__(self, other: object) -> bool:
        # numpy fields make the default equality ambiguous; compare field by field.
        if type(self) is not type(other):
            return NotImplemented
        for name in type(self).model_fields:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
                    return False
                if a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


# --------------------------------------------------------------------------- geometry


class Transform(BaseModel):
    """A rigid transform: position (m, ENU world) and unit quaternion (x, y, z, w)."""

    model_config = ConfigDict(extra="forbid")

    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)

    _unit = field_validator("orientation")(classmethod(lambda cls, q: _unit_quat(q)))


# --------------------------------------------------------------------------- messages


class Clock(Message):
    """Session clock tick, published by the world in simulated profiles.

    ``stamp`` is the sim time (s); ``wall_time`` the host wall clock (s, UNIX) at publication;
    ``speed`` the target real-time factor.
    """

    wall_time: FiniteFloat = 0.0
    speed: FiniteFloat = 1.0
    paused: bool = False


PoseSource = Literal["truth", "mocap", "estimate"]
#: Health of an estimated pose (SLAM): ``lost`` is no pose at all for navigation.
PoseHealth = Literal["tracking", "degraded", "lost"]


class Pose(Message):
    """Vehicle body pose in a frame (default ENU ``world``).

    ``position`` m, ``orientation`` quaternion (x, y, z, w) body FLU -> frame, ``velocity_mps``
    (ENU, m/s) and ``angular_velocity_radps`` (body, rad/s) optional.  ``latency_s`` is the
    capture-to-publication latency the source reports (mocap), ``tracking_valid`` its quality flag.
    ``health`` (estimates only, else ``None``): ``tracking``, ``degraded`` or ``lost``, with
    ``health_reason`` saying why it is not ``tracking``; a ``lost`` estimate also carries
    ``tracking_valid=False``, so consumers that only know that flag treat it as no pose.
    """

    position: Vec3
    orientation: Quat
    velocity_mps: Vec3 | None = None
    angular_velocity_radps: Vec3 | None = None
    frame: str = "world"
    source: PoseSource = "truth"
    latency_s: FiniteFloat | None = None
    tracking_valid: bool = True
    error_m: FiniteFloat | None = None
    health: PoseHealth | None = None
    health_reason: str = ""

    _unit = field_validator("orientation")(classmethod(lambda cls, q: _unit_quat(q)))

    def transform(self) -> Transform:
        """The pose as a :class:`Transform`."""
        return Transform(position=self.position, orientation=self.orientation)


class Imu(Message):
    """IMU sample in the body frame (FLU): rad/s and m/s^2 (specific force, gravity included)."""

    angular_velocity_radps: Vec3
    linear_acceleration_mps2: Vec3
    orientation: Quat | None = None
    frame: str = "body"

    @field_validator("orientation")
    @classmethod
    def _unit(cls, q: Quat | None) -> Quat | None:
        return None if q is None else _unit_quat(q)


class Scan(Message):
    """One 3D LIDAR sweep, as a spinning sensor produces it.

    ``points``: (N, 3) float32, metres, each in the sensor frame (x forward, y left, z up) *at
    its own firing instant*: a sweep taken while moving is motion-distorted, as a real driver's
    output is.  ``times_s``: (N,) float32, s, each point's firing instant relative to ``stamp``
    (the end of the sweep, so the offsets lie in ``[-sweep period, 0]``).
    ``sensor_pose``: the sensor's pose in the world (ENU) at ``stamp``, or ``None`` when the
    producer does not know it (a real sensor's driver, the ``lidar`` service: the points are in
    the sensor frame only, and a consumer that needs the pose takes it from an estimator's
    ``scan/deskewed``).
    ``sensor_velocity_mps`` (world ENU, m/s) and ``sensor_angular_velocity_radps`` (sensor
    frame, rad/s), optional: the sensor's mean motion over the sweep as the producer knows it
    (the simulator: truth; a real driver: ``None``).  A consumer that maps with ``sensor_pose``
    de-skews with them (the mapper); an estimator must not read them.  A de-skewed scan (all
    points in the sensor frame at ``stamp``) has ``times_s`` all zero.
    A point whose range is >= ``max_range_m`` marks a ray with no return: consumers clear free
    space along it up to their own range limit and mark nothing occupied (OctoMap semantics).
    ``rings`` (N,) uint8 optional: laser channel of each point.
    ``sensor_track`` (K, 8) float64 optional: the sensor poses (sensor -> world, ENU) the
    simulator cast the sweep from, rows ``[t_s, x, y, z, qx, qy, qz, qw]`` on the session clock,
    interpolated between rows; a real sensor's driver leaves it ``None``.  It is the sweep's
    whole input besides the seed: ``flexhil replay --resimulate`` re-casts a HIL scan bit for
    bit from it where the recording lost one of the poses the twin used.
    """

    points: Points3f
    times_s: Float32Array
    sensor_pose: Transform | None
    sensor_model: str
    max_range_m: FiniteFloat = Field(gt=0.0)
    sensor_velocity_mps: Vec3 | None = None
    sensor_angular_velocity_radps: Vec3 | None = None
    rings: UInt8Array | None = None
    seq: int = 0
    sensor_track: PoseRows | None = None

    @field_validator("times_s", "rings")
    @classmethod
    def _per_point(cls, v: np.ndarray | None, info: ValidationInfo) -> np.ndarray | None:
        pts = info.data.get("points")
        if v is not None and pts is not None and len(v) != len(pts):
            raise ValueError(f"{info.field_name} has {len(v)} entries but points has "
                             f"{len(pts)}")
        return v


class MapUpdate(Message):
    """Cells whose class changed since the previous update.

    ``centers``: (K, 3) float32 voxel centres (m, ENU); ``states``: (K,) int8, -1 free,
    0 unknown, 1 occupied; ``seq`` increases by one per update; ``full`` marks a complete dump.
    """

    resolution_m: FiniteFloat = Field(gt=0.0)
    centers: Points3f
    states: Int8Array
    seq: int = 0
    full: bool = False
    scans_inserted: int = 0

    @field_validator("states")
    @classmethod
    def _states(cls, v: np.ndarray, info: ValidationInfo) -> np.ndarray:
        c = info.data.get("centers")
        if c is not None and len(v) != len(c):
            raise ValueError(f"states has {len(v)} entries but centers has {len(c)}")
        if v.size and (v.min() < -1 or v.max() > 1):
            raise ValueError("states must be -1 (free), 0 (unknown) or 1 (occupied)")
        return v


class MapSnapshot(Message):
    """Reply to a ``get`` on ``map``: the whole map as OctoMap ``.bt`` bytes plus voxel arrays.

    ``first_scan_stamp`` / ``last_scan_stamp`` (s, session clock): stamps of the first and the
    latest scan the map holds (``None``: none yet, or a map resumed from disk whose first scan
    is not known), so a recording's replay finds exactly the scans of the snapshot.
    """

    resolution_m: FiniteFloat = Field(gt=0.0)
    bt: bytes = b""
    occupied: Points3f
    free: Points3f | None = None
    seq: int = 0
    scans_inserted: int = 0
    first_scan_stamp: FiniteFloat | None = None
    last_scan_stamp: FiniteFloat | None = None


class Goal(Message):
    """Next exploration goal (m, ENU) with a desired heading (rad, ENU, CCW from east)."""

    goal_id: int = Field(ge=0)
    position: Vec3
    yaw_rad: FiniteFloat = 0.0
    kind: Literal["explore", "home", "manual"] = "explore"


class ExploreStatus(Message):
    """Explorer progress: coverage fraction, candidates left, done flag."""

    coverage: FiniteFloat = Field(ge=0.0, le=1.0)
    candidates: int = Field(ge=0)
    done: bool = False
    goal_id: int | None = None
    state: str = "exploring"
    strategy: str = "paper"


class Unreachable(Message):
    """The global planner could not find a free path to ``goal_id``; ``reason`` says why."""

    goal_id: int = Field(ge=0)
    position: Vec3
    reason: str


class Path(Message):
    """A list of waypoints (m, ENU), ``(N, 3)`` float64, for ``goal_id``.

    ``source`` is ``global`` (global planner) or ``local`` (reactive local planner);
    ``yaw_rad`` optional per-waypoint headings.
    """

    waypoints: Points3d
    source: Literal["global", "local", "manual"] = "global"
    goal_id: int = 0
    seq: int = 0
    yaw_rad: Float64Array | None = None

    @field_validator("yaw_rad")
    @classmethod
    def _yaw_len(cls, v: np.ndarray | None, info: ValidationInfo) -> np.ndarray | None:
        w = info.data.get("waypoints")
        if v is not None and w is not None and len(v) != len(w):
            raise ValueError(f"yaw_rad has {len(v)} entries but waypoints has {len(w)}")
        return v


class Setpoint(BaseModel):
    """A velocity setpoint (ENU m/s) and yaw rate (rad/s) as sent to the autopilot."""

    model_config = ConfigDict(extra="forbid")

    velocity_mps: Vec3 = (0.0, 0.0, 0.0)
    yaw_rate_radps: FiniteFloat = 0.0


class OnboardState(Message):
    """Platform state machine: current state, the previous one and why it changed."""

    state: str
    previous: str | None = None
    reason: str = ""
    last_setpoint: Setpoint | None = None
    armed: bool = False
    mode: str = ""
    waypoint_index: int | None = None
    waypoints_left: int = 0


class MissionCmd(Message):
    """A mission command for the onboard state machine."""

    command: Literal["takeoff", "start", "land", "abort"]
    altitude_m: FiniteFloat | None = None
    origin: str = ""


class Event(Message):
    """Something happened: ``kind`` (e.g. ``collision``), a human ``detail`` and typed data."""

    kind: str
    detail: str = ""
    data: dict[str, float | int | str | bool] = Field(default_factory=dict)

    @field_validator("data")
    @classmethod
    def _finite_data(cls, v: dict[str, Any]) -> dict[str, Any]:
        for k, x in v.items():
            if isinstance(x, float):
                _finite(x, f"data[{k!r}]")
        return v


def type_for_topic(topic: str) -> type[Message]:
    """Message type carried on ``topic`` (the topic table, :mod:`common.topics`, says)."""
    if topic.startswith("event/"):
        return Event
    # Imported here: common.topics imports this module for the message classes.
    from common.topics import lookup

    return lookup(topic).message


def __getattr__(name: str) -> Any:
    # ``TOPIC_TYPES`` is a view of the topic table, built on first use for the same reason.
    if name == "TOPIC_TYPES":
        from common.topics import types

        return types()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
