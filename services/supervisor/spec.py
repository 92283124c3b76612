"""Spec of the supervisor (``flexhil up`` / ``flexhil demo``): a bus tool, not a profile service."""

from __future__ import annotations

from common.spec import ALL_TOPICS, ServiceSpec

# It counts every topic's rate and records the run (raw subscription to everything), commands
# the mission, fetches the final map snapshot, and watches every liveliness token.  Its own
# bus, not common.runtime, so no separate clock subscription.  Its commands (up, demo) are
# mounted by services/cli.py, so no ``cli`` here.  ``event/map_saved`` marks the moment the
# run's map.bt was saved (and how many scans it holds) in the recording.  ``flexhil record``
# runs as its child and subscribes to everything; ``flexhil replay`` republishes whatever a
# recording holds, which a spec cannot list yet (publishes has no wildcard), and makes up
# `clock` ticks for recordings of wall-clock runs.  ``flexhil view`` (alone, or its child with
# --view) subscribes to everything and asks for the ``map`` snapshot under the same identity.
SPEC = ServiceSpec(
    name="supervisor",
    help="Start a profile's services, supervise them, drive and record the mission.",
    publishes=("mission/cmd", "event/map_saved", "clock"),
    subscribes=(ALL_TOPICS,),
    queries=("map",),
    watches_liveliness=True,
    sim_clock=False,
    also_runs=("recorder", "view"),
    hosts=("ground",),
)
