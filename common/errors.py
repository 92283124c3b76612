"""One exception hierarchy for the whole project.

Every error flexhil raises on purpose derives from :class:`FlexhilError`, with one subclass per
domain, so that a service shell can catch ``FlexhilError`` at its boundary, log it, count it and
keep running, while programming errors (``TypeError`` and friends) still surface.
"""

from __future__ import annotations


class FlexhilError(Exception):
    """Base class of every error flexhil raises on purpose."""


class DecodeError(FlexhilError):
    """A payload (Zenoh message, file, packet) could not be decoded or failed validation."""


class ConfigError(FlexhilError):
    """A profile, scene or parameter file is missing or invalid."""


class BusError(FlexhilError):
    """The Zenoh session could not be opened or a bus operation failed."""


class SecurityError(FlexhilError):
    """Security material (CA, certificates, keys, access rules) is missing or invalid."""


class BusTimeout(BusError):
    """A bus wait (query, liveliness, first message) passed its deadline."""


class BusInterrupted(BusError):
    """A bus wait (a client waiting for its router) was ended by a stop request."""


class SceneError(FlexhilError):
    """A scene description or mesh is invalid."""


class SensorError(FlexhilError):
    """A sensor model is misconfigured or received invalid input."""


class LidarError(SensorError):
    """A LIDAR data packet is malformed or foreign (truncated, bad block flag, wrong product).

    ``reason`` is a short machine-readable code (``length``, ``flag``, ``product``,
    ``return_mode``, ``azimuth``, ...) under which the driver counts the drop.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


class MapError(FlexhilError):
    """The occupancy map rejected an input or a file (e.g. a malformed ``.bt``)."""


class PlanningError(FlexhilError):
    """A planner could not produce a valid result from its input."""


class MavlinkError(FlexhilError):
    """A MAVLink exchange failed: no heartbeat, a refused or missing COMMAND_ACK, a bad message."""


class MocapError(FlexhilError):
    """A motion-capture packet or stream is invalid."""


class VehicleError(FlexhilError):
    """The vehicle (simulated or real) is in a state that forbids the requested action."""


class DeployError(FlexhilError):
    """Building, copying or installing the onboard deployment failed."""


class SupervisorError(FlexhilError):
    """The process supervisor (``flexhil up``) could not start or keep a service."""


class RecordingError(FlexhilError):
    """A flight recording (MCAP) is missing, corrupt or not a flexhil recording."""


class GeometryError(FlexhilError, ValueError):
    """A rotation or frame input is degenerate (zero or non-finite quaternion, wrong shape)."""
