"""Round trips for every message type, and a named DecodeError for every kind of bad input."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.codec import decode, encode
from common.errors import DecodeError, FlexhilError
from common.messages import (
    SCHEMA_VERSION,
    Clock,
    Event,
    ExploreStatus,
    Goal,
    Imu,
    MapSnapshot,
    MapUpdate,
    Message,
    MissionCmd,
    OnboardState,
    Path,
    Pose,
    Scan,
    Setpoint,
    Transform,
    Unreachable,
)

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)
stamp = st.floats(0, 1e9, allow_nan=False)


@st.composite
def quats(draw: st.DrawFn) -> tuple[float, float, float, float]:
    v = draw(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4))
    n = math.sqrt(sum(c * c for c in v))
    if n < 1e-3:
        return (0.0, 0.0, 0.0, 1.0)
    return tuple(c / n for c in v)  # type: ignore[return-value]


def pts(dtype: str) -> st.SearchStrategy[np.ndarray]:
    return arrays(dtype, st.tuples(st.integers(0, 50), st.just(3)),
                  elements=st.floats(-100, 100, width=32 if dtype == "float32" else 64))


transforms = st.builds(Transform, position=vec3, orientation=quats())

STRATEGIES: dict[type[Message], st.SearchStrategy[Message]] = {
    Clock: st.builds(Clock, stamp=stamp, wall_time=stamp, speed=st.floats(0.1, 100)),
    Pose: st.builds(Pose, stamp=stamp, position=vec3, orientation=quats(),
                    velocity_mps=st.none() | vec3,
                    source=st.sampled_from(["truth", "mocap", "estimate"]),
                    latency_s=st.none() | st.floats(0, 1),
                    health=st.none() | st.sampled_from(["tracking", "degraded", "lost"]),
                    health_reason=st.text(max_size=20)),
    Imu: st.builds(Imu, stamp=stamp, angular_velocity_radps=vec3,
                   linear_acceleration_mps2=vec3, orientation=st.none() | quats()),
    Scan: pts("float32").flatmap(lambda p: st.builds(
        Scan, stamp=stamp, points=st.just(p),
        times_s=arrays("float32", (len(p),), elements=st.floats(-0.125, 0, width=32)),
        sensor_pose=transforms, sensor_model=st.sampled_from(["vlp16", "hokuyo-slipring"]),
        max_range_m=st.floats(1, 200), sensor_velocity_mps=st.none() | vec3,
        sensor_angular_velocity_radps=st.none() | vec3)),
    MapUpdate: st.integers(0, 40).flatmap(lambda n: st.builds(
        MapUpdate, stamp=stamp, resolution_m=st.floats(0.01, 1),
        centers=arrays("float32", (n, 3), elements=st.floats(-50, 50, width=32)),
        states=arrays("int8", (n,), elements=st.integers(-1, 1)), seq=st.integers(0, 10**6))),
    MapSnapshot: st.builds(MapSnapshot, stamp=stamp, resolution_m=st.floats(0.01, 1),
                           bt=st.binary(max_size=200), occupied=pts("float32"),
                           free=st.none() | pts("float32")),
    Goal: st.builds(Goal, stamp=stamp, goal_id=st.integers(0, 10**6), position=vec3,
                    yaw_rad=st.floats(-4, 4)),
    ExploreStatus: st.builds(ExploreStatus, stamp=stamp, coverage=st.floats(0, 1),
                             candidates=st.integers(0, 1000), done=st.booleans()),
    Unreachable: st.builds(Unreachable, stamp=stamp, goal_id=st.integers(0, 100),
                           position=vec3, reason=st.text(max_size=40)),
    Path: st.builds(Path, stamp=stamp, waypoints=pts("float64"),
                    source=st.sampled_from(["global", "local"]), goal_id=st.integers(0, 99)),
    OnboardState: st.builds(OnboardState, stamp=stamp, state=st.sampled_from(["HOVER", "FLIGHT"]),
                            reason=st.text(max_size=30),
                            last_setpoint=st.none() | st.builds(Setpoint, velocity_mps=vec3)),
    MissionCmd: st.builds(MissionCmd, stamp=stamp,
                          command=st.sampled_from(["takeoff", "start", "land", "abort"])),
    Event: st.builds(Event, stamp=stamp, kind=st.sampled_from(["collision", "mission"]),
                     detail=st.text(max_size=30),
                     data=st.dictionaries(st.text(min_size=1, max_size=8),
                                          st.integers(-5, 5) | st.text(max_size=5), max_size=3)),
}


def test_every_message_type_has_a_strategy() -> None:
    concrete = {c for c in Message.registry.values()}
    assert concrete == set(STRATEGIES)


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
def test_round_trip(cls: type[Message]) -> None:
    @settings(max_examples=40, deadline=None)
    @given(STRATEGIES[cls])
    def check(msg: Message) -> None:
        back = decode(encode(msg), cls)
        assert back == msg
        assert type(back) is cls

    check()


def test_arrays_travel_as_raw_bytes_not_lists() -> None:
    scan = Scan(stamp=0, points=np.zeros((28800, 3), np.float32),
                times_s=np.zeros(28800, np.float32), sensor_pose=Transform(),
                sensor_model="vlp16", max_range_m=100)
    payload = encode(scan)
    # 28,800 * (3 + 1) * 4 bytes of data plus a small envelope; a list encoding would be ~3x
    # larger.
    assert 460_800 <= len(payload) < 460_800 + 512


def _pose() -> Pose:
    return Pose(stamp=1.0, position=(1, 2, 3), orientation=(0, 0, 0, 1))


def _raw(t: str, d: dict, v: int = SCHEMA_VERSION) -> bytes:
    return msgpack.packb({"t": t, "v": v, "d": d}, use_bin_type=True)


def _nd(arr: np.ndarray) -> msgpack.ExtType:
    return msgpack.ExtType(1, msgpack.packb([arr.dtype.name, list(arr.shape)]) + arr.tobytes())


def _scan_fields(points: object, times: object | None = None) -> dict:
    n = len(points) if isinstance(points, np.ndarray) else 10
    return {"stamp": 0.0, "points": points,
            "times_s": _nd(np.zeros(n, np.float32)) if times is None else times,
            "sensor_pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 1]},
            "sensor_model": "vlp16", "max_range_m": 100.0}


def _v1_scan() -> bytes:
    """A scan as a schema-1 build sent it: no per-point times."""
    fields = _scan_fields(_nd(np.zeros((10, 3), np.float32)))
    del fields["times_s"]
    return _raw("Scan", fields, v=1)


BAD = {
    "garbage": (b"\xc1\xc1\xc1 not msgpack", Pose, "not valid msgpack"),
    "random": (bytes(range(7, 60)), Pose, ""),
    "empty": (b"", Pose, "empty payload"),
    "truncated": (encode(_pose())[:-7], Pose, "truncated"),
    "wrong type": (encode(_pose()), Scan, "wrong message type: got 'Pose', expected 'Scan'"),
    "not an envelope": (msgpack.packb([1, 2, 3]), Pose, "no {t, v, d} envelope"),
    "missing field": (_raw("Pose", {"stamp": 1.0, "orientation": [0, 0, 0, 1]}), Pose,
                      "missing field 'position'"),
    "nan": (_raw("Pose", {"stamp": 1.0, "position": [float("nan"), 0, 0],
                          "orientation": [0, 0, 0, 1]}), Pose, "position"),
    "inf stamp": (_raw("Pose", {"stamp": float("inf"), "position": [0, 0, 0],
                                "orientation": [0, 0, 0, 1]}), Pose, "stamp"),
    "non-unit quaternion": (_raw("Pose", {"stamp": 1.0, "position": [0, 0, 0],
                                          "orientation": [0, 0, 0, 1.01]}), Pose,
                            "not unit length"),
    "wrong shape": (_raw("Scan", _scan_fields(_nd(np.zeros((10, 2), np.float32)))), Scan,
                    "array shape is (10, 2), expected (N, 3)"),
    "wrong dtype": (_raw("Scan", _scan_fields(_nd(np.zeros((10, 3), np.float64)))), Scan,
                    "array dtype is float64, expected float32"),
    "nan in array": (_raw("Scan", _scan_fields(_nd(np.full((4, 3), np.nan, np.float32)))), Scan,
                     "non-finite"),
    "short array bytes": (_raw("Scan", _scan_fields(msgpack.ExtType(
        1, msgpack.packb(["float32", [10, 3]]) + b"\0" * 20))), Scan, "truncated"),
    "bad dtype name": (_raw("Scan", _scan_fields(msgpack.ExtType(
        1, msgpack.packb(["object", [1, 3]]) + b"\0" * 24))), Scan, "not allowed"),
    "schema 1 scan (no times)": (_v1_scan(), Scan,
                                 "outdated schema version 1 for Scan: this build speaks"),
    "schema 1 pose": (_raw("Pose", {"stamp": 1.0, "position": [0, 0, 0],
                                    "orientation": [0, 0, 0, 1]}, v=1), Pose,
                      "outdated schema version 1 for Pose"),
    "scan without times": (_raw("Scan", {k: v for k, v in _scan_fields(
        _nd(np.zeros((10, 3), np.float32))).items() if k != "times_s"}), Scan,
        "missing field 'times_s'"),
    "times length": (_raw("Scan", _scan_fields(_nd(np.zeros((10, 3), np.float32)),
                                               _nd(np.zeros(9, np.float32)))), Scan,
                     "times_s has 9 entries but points has 10"),
    "times dtype": (_raw("Scan", _scan_fields(_nd(np.zeros((10, 3), np.float32)),
                                              _nd(np.zeros(10, np.float64)))), Scan,
                    "array dtype is float64, expected float32"),
    "bad health": (_raw("Pose", {"stamp": 1.0, "position": [0, 0, 0],
                                 "orientation": [0, 0, 0, 1], "health": "fine"}), Pose,
                   "health"),
    "unknown schema version": (_raw("Pose", {"stamp": 1.0, "position": [0, 0, 0],
                                             "orientation": [0, 0, 0, 1]}, v=99), Pose,
                               "unknown schema version 99"),
    "unexpected field": (_raw("Pose", {"stamp": 1.0, "position": [0, 0, 0],
                                       "orientation": [0, 0, 0, 1], "color": "red"}), Pose,
                         "unexpected field 'color'"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_raises_decode_error_naming_the_problem(case: str) -> None:
    payload, cls, text = BAD[case]
    with pytest.raises(DecodeError) as info:
        decode(payload, cls)
    assert text in str(info.value)
    assert isinstance(info.value, FlexhilError)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_raise_anything_but_decode_error(data: bytes) -> None:
    try:
        decode(data, Scan)
    except DecodeError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 255))
def test_mutated_payloads_never_raise_anything_but_decode_error(pos: int, byte: int) -> None:
    payload = bytearray(encode(Scan(stamp=0, points=np.ones((20, 3), np.float32),
                                    times_s=np.zeros(20, np.float32),
                                    sensor_pose=Transform(), sensor_model="x", max_range_m=9)))
    payload[pos % len(payload)] = byte
    try:
        decode(bytes(payload), Scan)
    except DecodeError:
        pass


def test_python_side_arrays_are_cast_and_validated() -> None:
    p = Path(stamp=0, waypoints=[[0, 0, 1], [1, 1, 1]])
    assert p.waypoints.dtype == np.float64 and p.waypoints.shape == (2, 3)
    with pytest.raises(ValueError, match="non-finite"):
        Path(stamp=0, waypoints=[[0, 0, np.nan]])
    with pytest.raises(ValueError, match="states has 1 entries but centers has 2"):
        MapUpdate(stamp=0, resolution_m=0.1, centers=np.zeros((2, 3)), states=[1])


def test_quaternion_within_tolerance_is_normalised() -> None:
    p = Pose(stamp=0, position=(0, 0, 0), orientation=(0, 0, 0, 1.0005))
    assert math.isclose(sum(c * c for c in p.orientation), 1.0, rel_tol=1e-12)
