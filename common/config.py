"""Profiles: the one switch between the five configurations.

A profile is a YAML file (shipped ones under ``common/data/profiles/``, see
:mod:`common.resources`; or ``$FLEXHIL_PROFILE_DIR``; or any path) saying which services run, on
which host, the pose source, the Zenoh endpoints and each service's parameters.  Loading
resolves, in order of precedence (highest last):

1. the YAML file,
2. environment variables ``FLEXHIL_<PATH>`` with ``__`` between levels, e.g.
   ``FLEXHIL_ZENOH__MODE=client`` or ``FLEXHIL_SERVICES__MAPPER__PARAMS__RESOLUTION_M=0.2``,
3. explicit ``--set path.to.field=value`` overrides (CLI), values parsed as YAML scalars.

Each service owns its parameter model (``services/<name>/params.py: Params``, named by its spec).
This module does not import ``services``: the caller hands in a :class:`~common.spec.Catalog`
(``load_profile(..., catalog=REGISTRY)``), or the ``services`` package installs its registry as
the default with :func:`set_default_catalog` when it is imported.  With a catalog, the profile
validates ``services.<name>`` names and ``services.<name>.params`` against it, so a typo or a
bad value fails at load time with the field named.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    ValidationInfo,
    field_validator,
)

from common.errors import ConfigError
from common.keys import check_vehicle
from common.resources import profile_dir
from common.security import SecurityConfig
from common.spec import Catalog, Host

log = logging.getLogger(__name__)

#: Where profile names are looked up (``$FLEXHIL_PROFILE_DIR`` at import, else the shipped ones).
PROFILE_DIR = profile_dir()
PROFILES: tuple[str, ...] = ("sim", "sim-slam", "hil", "hil-slam", "autonomous")
ENV_PREFIX = "FLEXHIL_"
# Variables that configure tooling, not the profile.
_ENV_RESERVED = {"FLEXHIL_PROFILE_DIR", "FLEXHIL_LOG_LEVEL", "FLEXHIL_RUNS_DIR", "FLEXHIL_PROFILE",
                 "FLEXHIL_VENV", "FLEXHIL_VEHICLE_NAME",
                 # common.runtime (stop with the mission driver) and docker-compose.yml's own
                 # settings (world speed, the mission container's user).
                 "FLEXHIL_EXIT_WITH", "FLEXHIL_SPEED", "FLEXHIL_UID", "FLEXHIL_GID",
                 # The supervisor's lock directory and its children's lifeline
                 # (services/supervisor/lock.py, common/lifeline.py).
                 "FLEXHIL_RUNTIME_DIR", "FLEXHIL_PARENT_PID", "FLEXHIL_ORPHAN_GRACE_S",
                 "FLEXHIL_ORPHAN_DELAY_S"}

__all__ = ["Host"]



def ipv4_address(value: str) -> str:
    """``value`` if it is a dotted IPv4 address, else ``ValueError`` naming it.

    The shared check of every parameter model's address fields (mocap, labsim, lidar, world),
    for use in their ``field_validator``s.
    """
    import ipaddress

    try:
        ipaddress.IPv4Address(value)
    except ValueError:
        raise ValueError(f"{value!r} is not an IPv4 address") from None
    return value

class ZenohConfig(BaseModel):
    """How a service joins the Zenoh network."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = Field(
        "peer", description="Zenoh session mode"
    )
    connect: list[str] = Field(
        default_factory=list, description="endpoints to connect to, e.g. tcp/127.0.0.1:7447"
    )
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on")
    multicast_scouting: bool = Field(
        False, description="UDP multicast discovery; off so labs do not cross-talk"
    )
    timeout_s: float = Field(10.0, gt=0, description="deadline of one attempt to open the "
                             "session")
    connect_timeout_s: float | None = Field(
        None, gt=0, description="a service in client mode waits for its router this long at "
        "most, retrying with backoff, then fails naming the endpoints (--connect-timeout); "
        "null: forever, like a daemon")
    config_file: str | None = Field(
        None, description="json5 Zenoh config to start from (TLS, access rules, limits); "
        "mode and endpoints above are written over it")

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            proto, _, rest = ep.partition("/")
            if proto not in {"tcp", "udp", "quic", "tls", "ws", "unixsock-stream"} or not rest:
                raise ValueError(f"endpoint {ep!r} must look like tcp/HOST:PORT")
        return v


class HostConfig(BaseModel):
    """A machine of the deployment (ground station, onboard computer, lab stand-in)."""

    model_config = ConfigDict(extra="forbid")

    address: str = Field("127.0.0.1", description="address other hosts reach it at")
    description: str = ""


class ServiceEntry(BaseModel):
    """One service of the profile."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    host: Host = "ground"
    params: dict[str, Any] = Field(default_factory=dict)


class MissionConfig(BaseModel):
    """What the supervisor does once the services are up."""

    model_config = ConfigDict(extra="forbid")

    autostart: bool = Field(True, description="send takeoff then start once all are alive")
    takeoff_altitude_m: float = Field(1.5, gt=0.2, lt=50.0)
    max_duration_s: float = Field(600.0, gt=0, description="mission deadline (session clock)")


class MavlinkSigningConfig(BaseModel):
    """MAVLink 2 signing between the onboard and the autopilot (one key, both ends)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        False, description="sign MAVLink and refuse unsigned or wrongly signed messages "
        "(onboard, simulated autopilot, lab stand-in); on in hil, hil-slam and autonomous"
    )
    key_file: str | None = Field(
        None, description="the 32-byte key (64 hex digits, mode 0600); default "
        "$XDG_CONFIG_HOME/flexhil/security/<profile>/mavlink.key"
    )


class Profile(BaseModel):
    """A whole-system configuration (one of the five, or a user's own file)."""

    model_config = ConfigDict(extra="forbid")

    name: str
    description: str = ""
    vehicle: str = "uav1"
    pose_source: Literal["truth", "mocap", "estimate"]
    clock: Literal["sim", "wall"] = "wall"
    seed: int = 0
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    security: SecurityConfig = Field(default_factory=SecurityConfig)
    hosts: dict[str, HostConfig] = Field(default_factory=dict)
    mission: MissionConfig = Field(default_factory=MissionConfig)
    mavlink_signing: MavlinkSigningConfig = Field(default_factory=MavlinkSigningConfig)
    services: dict[str, ServiceEntry] = Field(default_factory=dict)
    # The catalog the profile was validated against (service names, parameter models).
    _catalog: Catalog | None = PrivateAttr(default=None)

    @field_validator("vehicle")
    @classmethod
    def _vehicle(cls, v: str) -> str:
        try:
            return check_vehicle(v)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("services")
    @classmethod
    def _known_services(
        cls, v: dict[str, ServiceEntry], info: ValidationInfo
    ) -> dict[str, ServiceEntry]:
        catalog = (info.context or {}).get("catalog")
        if catalog is None:
            return v
        known = list(catalog.names())
        unknown = sorted(set(v) - set(known))
        if unknown:
            raise ValueError(f"unknown service(s) {unknown}; known: {known}")
        return v

    @property
    def catalog(self) -> Catalog | None:
        """The catalog this profile was validated against (None: names unchecked)."""
        return self._catalog

    @property
    def pose_topic(self) -> str:
        """The topic navigation reads its pose from: ``pose/<pose_source>``."""
        return f"pose/{self.pose_source}"

    def enabled_services(self) -> list[str]:
        """Enabled services, in the catalog's (start) order; file order without a catalog."""
        order = list(self._catalog.names()) if self._catalog else list(self.services)
        return [s for s in order if s in self.services and self.services[s].enabled]

    def service(self, name: str) -> ServiceEntry:
        """The entry of ``name`` (a default entry when the profile does not list it)."""
        if self._catalog is not None and name not in self._catalog:
            raise ConfigError(f"unknown service {name!r}; known: {list(self._catalog.names())}")
        return self.services.get(name, ServiceEntry(enabled=False))

    def params_for(self, name: str) -> BaseModel:
        """Validated parameters of service ``name`` (its ``services.<name>.params`` section).

        Raises
        ------
        ConfigError
            Invalid parameters, or the profile was loaded without a catalog.
        """
        return _validate_params(name, self.service(name).params, self._need_catalog())

    def _need_catalog(self) -> Catalog:
        if self._catalog is None:
            raise ConfigError("profile loaded without a service catalog: its service parameters "
                              "cannot be validated (pass catalog=services.registry.REGISTRY)")
        return self._catalog


# The catalog used when a caller passes none: installed by the ``services`` package on import.
_default_catalog: Catalog | Callable[[], Catalog] | None = None


def set_default_catalog(catalog: Catalog | Callable[[], Catalog] | None) -> None:
    """Install the catalog :func:`load_profile` uses when it is given none.

    ``catalog`` may be a zero-argument callable returning it, so the installer can defer
    importing every service's spec until a profile is actually loaded.
    """
    global _default_catalog
    _default_catalog = catalog


def default_catalog() -> Catalog | None:
    """The installed default catalog (resolving a deferred one), or None."""
    global _default_catalog
    if callable(_default_catalog) and not isinstance(_default_catalog, Catalog):
        _default_catalog = _default_catalog()
    return _default_catalog


def params_model(service: str, catalog: Catalog | None = None) -> type[BaseModel] | None:
    """The parameter model of a service, or ``None`` when the service defines none yet."""
    cat = catalog if catalog is not None else default_catalog()
    if cat is None:
        raise ConfigError("no service catalog: cannot tell the parameters of "
                          f"service {service!r}")
    return cat.params_model(service)


def _validate_params(service: str, raw: Mapping[str, Any], catalog: Catalog) -> BaseModel:
    model = catalog.params_model(service)
    if model is None:
        if raw:
            raise ConfigError(
                f"services.{service}.params: service {service!r} takes no parameters yet"
            )

        class _Empty(BaseModel):
            model_config = ConfigDict(extra="forbid")

        return _Empty()
    try:
        return model.model_validate(dict(raw))
    except ValidationError as exc:
        raise ConfigError(_describe(exc, prefix=f"services.{service}.params")) from None


def _describe(exc: ValidationError, prefix: str = "") -> str:
    lines = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err.get("loc", ()))
        field = ".".join(p for p in (prefix, loc) if p) or "<root>"
        if err.get("type") == "extra_forbidden":
            lines.append(f"{field}: unknown field")
        elif err.get("type") == "missing":
            lines.append(f"{field}: field required")
        else:
            lines.append(f"{field}: {err.get('msg')} (got {err.get('input')!r})")
    return "invalid configuration: " + "; ".join(lines)


def _parse_scalar(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _set_path(tree: dict[str, Any], path: Sequence[str], value: Any, origin: str) -> None:
    node = tree
    for part in path[:-1]:
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"{origin}: {'.'.join(path)} goes through a non-mapping value")
        node = nxt
    node[path[-1]] = value


def _env_overrides(env: Mapping[str, str]) -> list[tuple[list[str], Any, str]]:
    out = []
    for name, value in sorted(env.items()):
        if not name.startswith(ENV_PREFIX) or name in _ENV_RESERVED:
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__") if p]
        if path:
            out.append((path, _parse_scalar(value), f"environment variable {name}"))
    return out


def resolve_profile_path(name_or_path: str | os.PathLike[str]) -> Path:
    """Path of a profile given by name (``sim``) or as a path to a YAML file."""
    text = str(name_or_path)
    if not text:
        raise ConfigError("no profile given")
    candidate = Path(text)
    if candidate.suffix in (".yaml", ".yml") or os.sep in text:
        if not candidate.is_file():
            raise ConfigError(f"profile file {text!r} does not exist")
        return candidate
    path = PROFILE_DIR / f"{text}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))
        raise ConfigError(f"unknown profile {text!r}; known profiles: {', '.join(known)}")
    return path


def load_raw(path: Path) -> dict[str, Any]:
    """Read a YAML mapping, raising :class:`ConfigError` on any problem."""
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping at the top level")
    return data


def load_profile(
    name_or_path: str | os.PathLike[str],
    sets: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
    validate_params: bool = True,
    catalog: Catalog | None = None,
) -> Profile:
    """Load, override and validate a profile.

    Parameters
    ----------
    name_or_path
        Profile name (a file of :data:`PROFILE_DIR`) or a path to a YAML file.
    sets
        ``dotted.path=value`` overrides, highest precedence.
    env
        Environment to read ``FLEXHIL_*`` overrides from (default ``os.environ``).
    validate_params
        Also validate every service's ``params`` section against its model.
    catalog
        The services a profile may name and their parameter models (default: the one
        installed by :func:`set_default_catalog`; with none, service names and parameters are
        not checked and :meth:`Profile.params_for` raises).

    Raises
    ------
    ConfigError
        Unknown profile, unreadable file, or an invalid value (the message names the field).
    """
    path = resolve_profile_path(name_or_path)
    raw = load_raw(path)
    for p, value, origin in _env_overrides(os.environ if env is None else env):
        _set_path(raw, p, value, origin)
    for item in sets:
        dotted, sep, value = item.partition("=")
        if not sep or not dotted.strip():
            raise ConfigError(f"override {item!r} must look like path.to.field=value")
        _set_path(raw, dotted.strip().split("."), _parse_scalar(value), f"--set {item}")
    cat = catalog if catalog is not None else default_catalog()
    try:
        profile = Profile.model_validate(raw, context={"catalog": cat})
    except ValidationError as exc:
        raise ConfigError(_describe(exc)) from None
    profile._catalog = cat
    if validate_params and cat is not None:
        for name, entry in profile.services.items():
            _validate_params(name, entry.params, cat)
    return profile


def profile_as_dict(profile: Profile, with_defaults: bool = True) -> dict[str, Any]:
    """The resolved profile as plain data, service params expanded with their defaults."""
    data = profile.model_dump(mode="json")
    if with_defaults and profile.catalog is not None:
        for name in profile.services:
            data["services"][name]["params"] = profile.params_for(name).model_dump(mode="json")
    return data
