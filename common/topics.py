"""The topic table: every topic of the bus, its message type and its QoS, written once.

:mod:`common.keys` (key validation), :mod:`common.bus` (QoS of publishers),
:mod:`common.messages` (``TOPIC_TYPES``, the decode type) and ``flexhil topics`` (the printed
table) all read :data:`TABLE`; nothing else lists topics.  Who publishes and who subscribes is
in the service specs (``services/<name>/spec.py``), not here, so that adding a service never
edits this file.

QoS is kept as plain names (``"real_time"``, ``"block"``) so that this module, and everything
that validates keys, does not need Zenoh; :func:`common.bus.qos_for` maps them to Zenoh's enums.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from common.messages import (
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
    Unreachable,
)

Priority = Literal["real_time", "interactive_high", "data"]
Congestion = Literal["block", "drop"]

#: ``<kind>`` of ``event/<kind>``: one key chunk (same rule as vehicle names).
_KIND = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{0,63}$")
#: Prefix of the one topic family of the table.
EVENT_PREFIX = "event/"


@dataclass(frozen=True)
class TopicQoS:
    """Zenoh publication settings of a topic, as names (see :func:`common.bus.qos_for`).

    Attributes
    ----------
    priority
        ``real_time`` (control loops), ``interactive_high`` (planning traffic), ``data`` (bulk).
    congestion
        ``block``: the publisher waits rather than lose a sample; ``drop``: stale samples go.
    express
        Send at once instead of batching (lower latency, more packets).
    """

    priority: Priority
    congestion: Congestion
    express: bool

    def label(self) -> str:
        """Short text for tables, e.g. ``real_time/block/express``."""
        return f"{self.priority}/{self.congestion}" + ("/express" if self.express else "")


# Loss or delay of these is a safety problem: never dropped, sent ahead of bulk data.
CONTROL = TopicQoS("real_time", "block", True)
# Poses: latest value wins.  First out, but dropped rather than queued under congestion: a
# queue drains after a stall as a burst of old poses (the onboard judges poses by their stamp,
# issue 15), while dropping keeps the newest moving.
POSE = TopicQoS("real_time", "drop", True)
# Planning traffic: small, must arrive, not latency critical.
INTERACTIVE = TopicQoS("interactive_high", "block", False)
# Bulk data where only the newest matters: dropped under congestion.
BULK_DROP = TopicQoS("data", "drop", False)
# Map deltas: a dropped one leaves its cells missing from every replica until they change
# again (a trunk the planners never learn of), so they queue rather than drop.  A slow consumer
# throttles the mapper's publishing; its scan inbox then drops the oldest scans, and the map
# stays consistent.
BULK_BLOCK = TopicQoS("data", "block", False)
#: QoS of a name that is not in the table (tools' ad-hoc keys).
DEFAULT_QOS = INTERACTIVE


@dataclass(frozen=True)
class Topic:
    """One row of the topic table.

    Attributes
    ----------
    name
        Topic under ``flexhil/<vehicle>/``; ``event/<kind>`` for the event family.
    message
        Message type it carries (what decoding validates against).
    qos
        Publication settings.
    doc
        One line for ``flexhil topics`` and the docs.
    """

    name: str
    message: type[Message]
    qos: TopicQoS
    doc: str

    @property
    def family(self) -> bool:
        """True for ``event/<kind>``, which stands for a whole family of keys."""
        return self.name.endswith("/<kind>")


#: Every topic of DESIGN.md, in its order; ``event/<kind>`` last.
TABLE: tuple[Topic, ...] = (
    Topic("clock", Clock, CONTROL, "session clock tick (simulated profiles)"),
    Topic("pose/truth", Pose, POSE, "ground-truth pose (simulation, lab stand-in)"),
    Topic("pose/mocap", Pose, POSE, "motion-capture pose"),
    Topic("pose/estimate", Pose, POSE, "SLAM pose estimate with health"),
    Topic("imu", Imu, CONTROL, "inertial samples"),
    Topic("scan", Scan, BULK_DROP, "LIDAR scan, sensor frame, per-point time"),
    Topic("scan/deskewed", Scan, BULK_DROP,
          "scan de-skewed to its stamp, posed by SLAM (the map's input with an estimate)"),
    Topic("map/update", MapUpdate, BULK_BLOCK, "occupancy map delta (<= 5 Hz)"),
    Topic("map", MapSnapshot, BULK_DROP, "map snapshot (queryable, OctoMap .bt)"),
    Topic("explore/goal", Goal, INTERACTIVE, "next exploration goal"),
    Topic("explore/status", ExploreStatus, INTERACTIVE, "coverage, done flag"),
    Topic("explore/unreachable", Unreachable, INTERACTIVE, "goal the planner cannot reach"),
    Topic("path/global", Path, INTERACTIVE, "free path to the goal"),
    Topic("path/local", Path, CONTROL, "waypoints for the vehicle"),
    Topic("onboard/state", OnboardState, CONTROL, "onboard state machine, setpoint"),
    Topic("mission/cmd", MissionCmd, CONTROL, "takeoff, start, land, abort"),
    Topic("event/<kind>", Event, CONTROL, "events, e.g. event/collision"),
)

_BY_NAME: dict[str, Topic] = {t.name: t for t in TABLE if not t.family}
_EVENT: Topic = next(t for t in TABLE if t.family)

#: Names of the fixed topics (everything but the ``event/<kind>`` family), table order.
NAMES: tuple[str, ...] = tuple(_BY_NAME)
#: The pose topics; a navigation service reads the one its profile's ``pose_source`` names.
POSES: tuple[str, ...] = tuple(n for n in NAMES if n.startswith("pose/"))


def is_event(name: str) -> bool:
    """True if ``name`` is ``event/<kind>`` with a valid ``<kind>``."""
    return name.startswith(EVENT_PREFIX) and bool(_KIND.match(name[len(EVENT_PREFIX):]))


def find(name: str) -> Topic | None:
    """The table row of ``name`` (``event/collision`` gives the ``event/<kind>`` row), or None.

    ``event/*`` (every event) and ``event/<kind>`` itself also give the family row.
    """
    row = _BY_NAME.get(name)
    if row is not None:
        return row
    if is_event(name) or name in (_EVENT.name, EVENT_PREFIX + "*"):
        return _EVENT
    return None


def lookup(name: str) -> Topic:
    """Like :func:`find`, but an unknown name raises ``KeyError``."""
    row = find(name)
    if row is None:
        raise KeyError(f"no message type for topic {name!r}")
    return row


def qos_of(name: str) -> TopicQoS:
    """QoS of ``name``; :data:`DEFAULT_QOS` for a name outside the table."""
    row = find(name)
    return row.qos if row is not None else DEFAULT_QOS


def types() -> dict[str, type[Message]]:
    """``{topic: message type}`` of the fixed topics (the old ``TOPIC_TYPES``)."""
    return {name: row.message for name, row in _BY_NAME.items()}
