"""The topic table: one row per topic, and the behaviour read from it is what it was.

The reference rules below are copies of what keys.py, bus.py and messages.py hard-coded before
the table existed (issue 13); the table must reproduce them exactly.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from common import keys, messages, topics
from common.bus import qos_for
from common.errors import ConfigError
from common.messages import Event

REPO = Path(__file__).resolve().parents[2]

# ------------------------------------------------------------------ the rules before the table

_OLD_TOPICS = ("clock", "pose/truth", "pose/mocap", "pose/estimate", "imu", "scan", "map/update",
               "map", "explore/goal", "explore/status", "explore/unreachable", "path/global",
               "path/local", "onboard/state", "mission/cmd")
_OLD_TYPES = {
    "clock": messages.Clock, "pose/truth": messages.Pose, "pose/mocap": messages.Pose,
    "pose/estimate": messages.Pose, "imu": messages.Imu, "scan": messages.Scan,
    "map/update": messages.MapUpdate, "map": messages.MapSnapshot, "explore/goal": messages.Goal,
    "explore/status": messages.ExploreStatus, "explore/unreachable": messages.Unreachable,
    "path/global": messages.Path, "path/local": messages.Path,
    "onboard/state": messages.OnboardState, "mission/cmd": messages.MissionCmd,
}
#: Topics added since the table exists, with their types (issue 14: SLAM's de-skewed scan).
_ADDED = {"scan/deskewed": messages.Scan}
_NAMES = ("clock", "pose/truth", "pose/mocap", "pose/estimate", "imu", "scan", "scan/deskewed",
          "map/update", "map", "explore/goal", "explore/status", "explore/unreachable",
          "path/global", "path/local", "onboard/state", "mission/cmd")
_OLD_CONTROL = ("clock", "imu", "path/local", "mission/cmd", "onboard/state", "event/")


def _old_qos(topic: str) -> tuple[zenoh.Priority, zenoh.CongestionControl, bool]:
    if topic.startswith("pose/"):  # latest value: first out, dropped rather than queued
        return zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, True
    if any(topic == t or (t.endswith("/") and topic.startswith(t)) for t in _OLD_CONTROL):
        return zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK, True
    if topic in ("scan", "map"):
        return zenoh.Priority.DATA, zenoh.CongestionControl.DROP, False
    if topic == "map/update":
        return zenoh.Priority.DATA, zenoh.CongestionControl.BLOCK, False
    return zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.BLOCK, False


# ------------------------------------------------------------------ table


def test_table_is_the_design_topic_list() -> None:
    assert topics.NAMES == _NAMES
    assert keys.TOPICS == _NAMES
    assert set(_NAMES) == set(_OLD_TOPICS) | set(_ADDED)
    assert [t.name for t in topics.TABLE if t.family] == ["event/<kind>"]
    assert len({t.name for t in topics.TABLE}) == len(topics.TABLE)
    assert topics.POSES == ("pose/truth", "pose/mocap", "pose/estimate")


@pytest.mark.parametrize("topic", [*_OLD_TOPICS, "event/collision", "event/x-1"])
def test_qos_unchanged(topic: str) -> None:
    q = qos_for(topic)
    assert (q.priority, q.congestion, q.express) == _old_qos(topic)


def test_the_deskewed_scan_travels_like_the_scan() -> None:
    assert qos_for("scan/deskewed") == qos_for("scan")


def test_decode_types_unchanged() -> None:
    assert messages.TOPIC_TYPES == {**_OLD_TYPES, **_ADDED}
    for name, cls in _OLD_TYPES.items():
        assert messages.type_for_topic(name) is cls
    assert messages.type_for_topic("event/collision") is Event
    with pytest.raises(KeyError, match="no message type for topic 'nope'"):
        messages.type_for_topic("nope")


@pytest.mark.parametrize("topic", [*_OLD_TOPICS, "event/collision"])
def test_keys_accept_table_topics(topic: str) -> None:
    assert keys.key("uav1", topic) == f"flexhil/uav1/{topic}"


@pytest.mark.parametrize("topic", ["nope", "pose/gps", "event/", "event/a/b", "event/*", "Map"])
def test_keys_reject_others(topic: str) -> None:
    with pytest.raises(ConfigError, match="unknown topic"):
        keys.key("uav1", topic)


def test_find_and_lookup() -> None:
    ev = topics.find("event/collision")
    assert ev is not None and ev.family and ev.message is Event
    assert topics.find("event/*") is ev and topics.find("event/<kind>") is ev
    assert topics.find("nope") is None
    assert topics.qos_of("nope") == topics.DEFAULT_QOS
    assert topics.lookup("map").qos.congestion == "drop"
    assert topics.CONTROL.label() == "real_time/block/express"


# ------------------------------------------------------------------ flexhil topics


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=120, cwd=REPO,
                          env={"COLUMNS": "250", "PATH": "/usr/bin:/bin"})


def test_topics_json_lists_every_topic_with_roles() -> None:
    out = _cli("topics", "--json")
    assert out.returncode == 0, out.stderr
    rows = {r["topic"]: r for r in json.loads(out.stdout)}
    assert list(rows) == [t.name for t in topics.TABLE]
    assert rows["scan"]["type"] == "Scan"
    assert rows["scan"]["qos"] == {"priority": "data", "congestion": "drop", "express": False}
    assert set(rows["scan"]["publishers"]) == {"world", "lidar"}
    assert {"mapper", "slam"} <= set(rows["scan"]["subscribers"])
    assert rows["map"]["queryables"] == ["mapper"]
    assert {"explorer", "global_planner"} <= set(rows["map"]["queriers"])
    assert rows["mission/cmd"]["publishers"] == ["supervisor"]
    assert "onboard" in rows["event/<kind>"]["subscribers"]
    assert rows["pose/mocap"]["publishers"] == ["mocap"]
    # Every service that runs under common.runtime follows the sim clock.
    assert "mapper" in rows["clock"]["subscribers"]


def test_topics_table_prints() -> None:
    out = _cli("topics")
    assert out.returncode == 0, out.stderr
    for word in ("topic", "QoS", "publishers", "subscribers", "map/update", "MapUpdate",
                 "data/block", "real_time/block/express", "global_planner"):
        assert word in out.stdout, word
