"""Bounded inputs: per-topic payload caps and msgpack container limits, checked before
anything of the claimed size is allocated, and rate limits on commands and goals."""

from __future__ import annotations

import logging
import struct
import time
import tracemalloc

import msgpack
import numpy as np
import pytest

from common import topics
from common.bus import Bus
from common.codec import decode, encode
from common.config import ZenohConfig
from common.errors import DecodeError
from common.messages import MissionCmd, Path, Scan, Transform


def test_every_topic_has_a_cap_and_the_issue_s_numbers_hold() -> None:
    caps = {t.name: t.limits.max_bytes for t in topics.TABLE}
    assert caps["mission/cmd"] <= 4 * 1024
    assert caps["path/local"] <= 1024 * 1024 and caps["path/global"] <= 1024 * 1024
    # The biggest sensor's scan fits: Hokuyo slip-ring, 194,580 rays with rings and times.
    rays = 194_580
    scan = Scan(stamp=0.0, points=np.zeros((rays, 3), np.float32), sensor_pose=Transform(),
                sensor_model="hokuyo-slipring", max_range_m=30.0,
                rings=np.zeros(rays, np.uint8), times_s=np.zeros(rays, np.float32))
    assert len(encode(scan)) < caps["scan"]
    assert topics.lookup("mission/cmd").limits.rate_hz
    assert topics.lookup("explore/goal").limits.rate_hz


@pytest.mark.parametrize("row", topics.TABLE, ids=lambda r: r.name)
def test_oversized_payload_is_refused_before_any_copy(row: topics.Topic) -> None:
    payload = bytearray(row.limits.max_bytes + 1)
    tracemalloc.start()
    try:
        with pytest.raises(DecodeError) as err:
            decode(payload, row.message, row.limits, f"flexhil/uav1/{row.name}")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert row.name in str(err.value) and "max_bytes" in str(err.value)
    assert peak < 64 * 1024, f"decode allocated {peak} bytes before refusing"


def _huge_array_header(n: int) -> bytes:
    return b"\xdd" + struct.pack(">I", n)  # msgpack array32 header claiming n elements


@pytest.mark.parametrize("name", ["mission/cmd", "path/local", "scan", "map"])
def test_container_headers_over_the_limits_allocate_nothing(name: str) -> None:
    row = topics.lookup(name)
    # A small payload whose header claims 2^31 list entries (msgpack would allocate the list).
    forged = b"\x83\xa1t" + msgpack.packb(row.message.__name__) + b"\xa1v\x01\xa1d" + \
        _huge_array_header(2**31) + b"\x00" * 16
    tracemalloc.start()
    try:
        with pytest.raises(DecodeError) as err:
            decode(forged, row.message, row.limits, name)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "max_items" in str(err.value) and name in str(err.value)
    assert peak < 64 * 1024


def test_long_strings_in_a_command_are_refused() -> None:
    lim = topics.lookup("mission/cmd").limits
    ok = encode(MissionCmd(stamp=1.0, command="abort", origin="x" * 100))
    assert decode(ok, MissionCmd, lim).origin == "x" * 100
    bad = encode(MissionCmd(stamp=1.0, command="abort", origin="x" * 2000))
    assert len(bad) < lim.max_bytes  # under the cap, over the string limit
    with pytest.raises(DecodeError, match="max_str"):
        decode(bad, MissionCmd, lim, "mission/cmd")


def test_a_path_at_the_cap_still_decodes() -> None:
    lim = topics.lookup("path/local").limits
    n = (lim.max_bytes - 4096) // 24
    msg = Path(stamp=1.0, waypoints=np.zeros((n, 3)))
    assert len(decode(encode(msg), Path, lim).waypoints) == n


@pytest.mark.integration
def test_the_bus_drops_oversized_and_excess_samples_and_keeps_going(
        zenoh_endpoint: str, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)
    with Bus(ZenohConfig(mode="peer", listen=[zenoh_endpoint]), service="onboard") as rx, \
            Bus(ZenohConfig(mode="peer", connect=[zenoh_endpoint]), service="world") as tx:
        cmds: list[MissionCmd] = []
        scans: list[Scan] = []
        rx.subscribe("mission/cmd", cmds.append)
        rx.subscribe("scan", scans.append)
        deadline = time.monotonic() + 10
        while not cmds and time.monotonic() < deadline:
            tx.publish("mission/cmd", MissionCmd(stamp=0.0, command="land"))
            time.sleep(0.2)
        assert cmds, "no route"
        time.sleep(2.5)  # refill the token bucket
        cmds.clear()
        # Oversized: a 9 MiB "scan" and an 8 KiB "command", each refused on length.
        big = b"\x00" * (topics.lookup("scan").limits.max_bytes + 1024 * 1024)
        tracemalloc.start()
        tx.put_raw("mission/cmd", b"\x00" * 8192)
        # scan is a drop-under-congestion topic: Zenoh itself may drop a 9 MiB sample whose
        # fragments overflow a busy link's queue, so it is sent until one arrives.
        deadline = time.monotonic() + 20
        while rx.stats.of("scan").decode_errors < 1 and time.monotonic() < deadline:
            tx.put_raw("scan", big)
            t_next = time.monotonic() + 1.0
            while rx.stats.of("scan").decode_errors < 1 and time.monotonic() < t_next:
                time.sleep(0.05)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert rx.stats.of("scan").decode_errors >= 1
        assert rx.stats.of("scan").received == 0 and not scans
        assert peak < len(big) // 4, f"the receiver allocated {peak} B for a refused payload"
        assert "exceeds the topic's" in rx.stats.of("scan").last_error
        # ... and the service keeps receiving valid ones.
        tx.publish("mission/cmd", MissionCmd(stamp=1.0, command="start"))
        deadline = time.monotonic() + 5
        while not cmds and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [c.command for c in cmds] == ["start"]
        assert rx.stats.of("mission/cmd").decode_errors == 1
        # A flood of commands: the burst passes, the rest is dropped, counted and logged.
        lim = topics.lookup("mission/cmd").limits
        t0 = time.monotonic()
        for i in range(60):
            tx.publish("mission/cmd", MissionCmd(stamp=2.0 + i, command="abort"))
        deadline = time.monotonic() + 5
        stats = rx.stats.of("mission/cmd")
        while stats.received + stats.rate_limited < 61 and time.monotonic() < deadline:
            time.sleep(0.05)
        # What the bucket may let through: the burst plus its refill while the flood arrived
        # (a loaded machine spreads the flood's arrival out).
        allowed = lim.burst + 1 + int((lim.rate_hz or 0) * (time.monotonic() - t0))
        assert stats.rate_limited >= 60 - allowed, stats
        assert stats.rate_limited > 0 and len(cmds) <= 1 + allowed
        assert any("rate limit" in r.message for r in caplog.records)
