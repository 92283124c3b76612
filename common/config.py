"""Profiles: the one switch between the five configurations.

A profile is a YAML file under ``deploy/profiles/`` saying which services run, on which host,
the pose source, the Zenoh endpoints and each service's parameters.  Loading resolves, in order
of precedence (highest last):

1. the YAML file,
2. environment variables ``FLEXHIL_<PATH>`` with ``__`` between levels, e.g.
   ``FLEXHIL_ZENOH__MODE=client`` or ``FLEXHIL_SERVICES__MAPPER__PARAMS__RESOLUTION_M=0.2``,
3. explicit ``--set path.to.field=value`` overrides (CLI), values parsed as YAML scalars.

Each service owns its parameter model, ``services/<name>/params.py: Params``; the profile
validates ``services.<name>.params`` against it, so a typo or a bad value fails at load time with
the field named.
"""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from common.errors import ConfigError
from common.keys import SERVICES, check_vehicle

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[1]
PROFILE_DIR = Path(os.environ.get("FLEXHIL_PROFILE_DIR", REPO_ROOT / "deploy" / "profiles"))
PROFILES: tuple[str, ...] = ("sim", "sim-slam", "hil", "hil-slam", "autonomous")
ENV_PREFIX = "FLEXHIL_"
# Variables that configure tooling, not the profile.
_ENV_RESERVED = {"FLEXHIL_PROFILE_DIR", "FLEXHIL_LOG_LEVEL", "FLEXHIL_RUNS_DIR", "FLEXHIL_PROFILE",
                 "FLEXHIL_VENV", "FLEXHIL_VEHICLE_NAME"}

Host = Literal["ground", "onboard", "lab"]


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
    timeout_s: float = Field(10.0, gt=0, description="deadline to open the session")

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
    hosts: dict[str, HostConfig] = Field(default_factory=dict)
    mission: MissionConfig = Field(default_factory=MissionConfig)
    services: dict[str, ServiceEntry] = Field(default_factory=dict)

    @field_validator("vehicle")
    @classmethod
    def _vehicle(cls, v: str) -> str:
        try:
            return check_vehicle(v)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("services")
    @classmethod
    def _known_services(cls, v: dict[str, ServiceEntry]) -> dict[str, ServiceEntry]:
        unknown = sorted(set(v) - set(SERVICES))
        if unknown:
            raise ValueError(f"unknown service(s) {unknown}; known: {list(SERVICES)}")
        return v

    @property
    def pose_topic(self) -> str:
        """The topic navigation reads its pose from: ``pose/<pose_source>``."""
        return f"pose/{self.pose_source}"

    def enabled_services(self) -> list[str]:
        """Enabled services in the DESIGN.md order."""
        return [s for s in SERVICES if s in self.services and self.services[s].enabled]

    def service(self, name: str) -> ServiceEntry:
        """The entry of ``name`` (a default entry when the profile does not list it)."""
        if name not in SERVICES:
            raise ConfigError(f"unknown service {name!r}; known: {list(SERVICES)}")
        return self.services.get(name, ServiceEntry(enabled=False))

    def params_for(self, name: str) -> BaseModel:
        """Validated parameters of service ``name`` (its ``services.<name>.params`` section)."""
        return _validate_params(name, self.service(name).params)


def params_model(service: str) -> type[BaseModel] | None:
    """The ``Params`` model of a service, or ``None`` when the service defines none yet."""
    try:
        mod = importlib.import_module(f"services.{service}.params")
    except ModuleNotFoundError as exc:
        if exc.name in (f"services.{service}.params", f"services.{service}"):
            return None
        raise
    model = getattr(mod, "Params", None)
    if model is None or not (isinstance(model, type) and issubclass(model, BaseModel)):
        raise ConfigError(f"services/{service}/params.py defines no pydantic Params model")
    return model


def _validate_params(service: str, raw: Mapping[str, Any]) -> BaseModel:
    model = params_model(service)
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
) -> Profile:
    """Load, override and validate a profile.

    Parameters
    ----------
    name_or_path
        Profile name under ``deploy/profiles/`` or a path to a YAML file.
    sets
        ``dotted.path=value`` overrides, highest precedence.
    env
        Environment to read ``FLEXHIL_*`` overrides from (default ``os.environ``).
    validate_params
        Also validate every service's ``params`` section against its model.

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
    try:
        profile = Profile.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_describe(exc)) from None
    if validate_params:
        for name, entry in profile.services.items():
            _validate_params(name, entry.params)
    return profile


def profile_as_dict(profile: Profile, with_defaults: bool = True) -> dict[str, Any]:
    """The resolved profile as plain data, service params expanded with their defaults."""
    data = profile.model_dump(mode="json")
    if with_defaults:
        for name in profile.services:
            data["services"][name]["params"] = profile.params_for(name).model_dump(mode="json")
    return data
