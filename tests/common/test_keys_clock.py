"""Keys are built in one place; clocks keep period."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from common import keys
from common.clock import ManualClock, RateLoop, SimClock, WallClock
from common.errors import ConfigError
from common.messages import Clock


def test_keys() -> None:
    assert keys.key("uav1", "pose/mocap") == "flexhil/uav1/pose/mocap"
    assert keys.event("uav2", "collision") == "flexhil/uav2/event/collision"
    assert keys.alive("uav1", "mapper") == "flexhil/uav1/alive/mapper"
    assert keys.topic_of("flexhil/uav1/map/update") == "map/update"
    with pytest.raises(ConfigError):
        keys.key("uav1", "pose/gps")
    with pytest.raises(ConfigError):
        keys.key("a/b", "scan")


def test_sim_clock_follows_ticks_and_ignores_backwards() -> None:
    c = SimClock()
    c.feed(Clock(stamp=5.0))
    c.feed(Clock(stamp=4.0))
    assert c.now() == 5.0
    stop = threading.Event()
    assert not c.sleep_until(6.0, stop, max_wall_s=0.05)

    def later() -> None:
        time.sleep(0.05)
        c.feed(Clock(stamp=6.5))

    threading.Thread(target=later).start()
    assert c.sleep_until(6.0, stop, max_wall_s=2.0)


def test_rate_loop_on_manual_clock_keeps_grid() -> None:
    clock = ManualClock()
    loop = RateLoop(clock, 10.0)
    stop = threading.Event()
    ticks: list[float] = []

    def driver() -> None:
        for _ in range(100):
            clock.advance(0.01)
            time.sleep(0.001)
        stop.set()

    t = threading.Thread(target=driver)
    t.start()
    while loop.wait(stop):
        ticks.append(clock.now())
    t.join()
    assert len(ticks) >= 8
    periods = [round(b - a, 6) for a, b in itertools.pairwise(ticks)]
    assert all(abs(p - 0.1) < 0.0105 for p in periods), periods


def test_wall_clock_sleep_stops_on_event() -> None:
    stop = threading.Event()
    stop.set()
    assert WallClock().sleep_until(time.time() + 10, stop) is False


def test_offset_estimator_keeps_the_latency_floor_through_stalls_and_reboots() -> None:
    from common.clock import OffsetEstimator

    e = OffsetEstimator(resync_s=0.5)
    # Device time 0 at session 1000; deliveries take 2..10 ms.
    assert e.resolve(0.000, 1000.010) == pytest.approx(1000.010)
    assert e.resolve(0.005, 1000.007) == pytest.approx(1000.007)  # a faster one: the floor
    assert e.resolve(0.010, 1000.019) == pytest.approx(1000.012)  # a slower one keeps it
    # A 3 s stall, then the queued samples at once: stamped when taken, not when delivered.
    burst = [e.resolve(0.010 + 0.005 * k, 1003.5) for k in range(1, 50)]
    assert burst == pytest.approx([1000.012 + 0.005 * k for k in range(1, 50)])
    assert e.resyncs == 0
    # The device reboots: its clock restarts at 0 at session 1010.  Samples look 1010 s late;
    # after resync_s of that the floor is re-anchored on them.
    t = [e.resolve(0.01 * k, 1010.0 + 0.01 * k + 0.002) for k in range(60)]
    assert e.resyncs == 1
    assert t[-1] == pytest.approx(1010.0 + 0.59 + 0.002)
    # The device clock jumps ahead (set from GPS): adopted at once, counted.
    assert e.resolve(5000.0, 1011.0) == pytest.approx(1011.0) and e.resyncs == 2
    with pytest.raises(ValueError):
        OffsetEstimator(resync_s=0.0)
