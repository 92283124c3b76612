"""Plan an onboard deployment as an ordered list of steps; nothing here touches the system.

A deployment builds the project wheel and a wheelhouse of its *base* dependencies on the ground
station, copies them to the onboard computer over ssh, creates a virtualenv there offline
(``pip install --no-index``), writes the profile and a Zenoh client configuration pointing at the
ground router, installs ``flexhil-onboard.service`` (systemd) or a pid-file launcher, and starts it.

:func:`plan_deploy` returns the steps; ``flexhil deploy onboard --dry-run`` prints them and the
executor in :mod:`services.deploy.cli` runs them.  Every argument that ends up in a remote shell
command or a systemd unit is validated here, so a typo cannot turn into shell injection or a
systemd ``%`` specifier.
"""

from __future__ import annotations

import hashlib
import json
import re
import shlex
import tomllib
from dataclasses import dataclass, field

from common.errors import DeployError

UNIT_NAME = "flexhil-onboard.service"
#: The MAVLink signing key's name in the staged files and under ``<prefix>/etc/security/``.
MAVLINK_KEY_NAME = "mavlink.key"
#: Staged files written with mode 0600 (secrets).
SECRET_FILES = frozenset({MAVLINK_KEY_NAME})
LAUNCHER_NAME = "flexhil-onboard-launch"
DEFAULT_PREFIX = "/opt/flexhil"
#: The system user the systemd unit runs the service as (created by the installer).
SERVICE_USER = "flexhil"
INIT_SYSTEMS = ("auto", "systemd", "launcher")
#: What of the checkout goes into the wheel (see pyproject's packages.find and readme).
SOURCE_ITEMS = ("pyproject.toml", "README.md", "common", "services")

_HOST = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,252}$")
_USER = re.compile(r"^[A-Za-z_][A-Za-z0-9._-]{0,31}$")
_PATH = re.compile(r"^[A-Za-z0-9_./+-]+$")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/([A-Za-z0-9._-]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
_SSH_OPTION = re.compile(r"^[A-Za-z][A-Za-z0-9]*=[^\s;&|`$<>\\\"']*$")


@dataclass(frozen=True)
class SshTarget:
    """Where to deploy: ``[user@]host`` plus ssh connection options."""

    host: str
    user: str | None = None
    port: int = 22
    identity: str | None = None
    #: Extra ``-o Key=Value`` options (e.g. ``UserKnownHostsFile=...``).
    options: tuple[str, ...] = ()

    @property
    def destination(self) -> str:
        return f"{self.user}@{self.host}" if self.user else self.host


def parse_target(
    spec: str,
    port: int = 22,
    identity: str | None = None,
    options: tuple[str, ...] = (),
) -> SshTarget:
    """Parse ``user@host`` (or ``host``) into an :class:`SshTarget`, validating every part.

    Raises
    ------
    DeployError
        If the user, host, port, identity path or an ssh option is malformed.
    """
    user: str | None
    if "@" in spec:
        user, host = spec.rsplit("@", 1)
        if not _USER.match(user):
            raise DeployError(f"invalid user {user!r} in target {spec!r}")
    else:
        user, host = None, spec
    if not _HOST.match(host):
        raise DeployError(
            f"invalid host {host!r} in target {spec!r}: use a hostname or IPv4 address"
        )
    if not 1 <= int(port) <= 65535:
        raise DeployError(f"ssh port {port} is out of range 1..65535")
    if identity is not None and not _PATH.match(identity):
        raise DeployError(f"identity path {identity!r} contains characters that are not allowed")
    for opt in options:
        if not _SSH_OPTION.match(opt):
            raise DeployError(f"ssh option {opt!r} must look like Key=Value without shell syntax")
    return SshTarget(host=host, user=user, port=int(port), identity=identity, options=options)


def parse_endpoint(endpoint: str) -> str:
    """Return a Zenoh endpoint such as ``tcp/10.0.0.1:7447`` if valid, else raise DeployError."""
    m = _ENDPOINT.match(endpoint or "")
    if not m or not 1 <= int(m.group(3)) <= 65535:
        raise DeployError(
            f"invalid Zenoh endpoint {endpoint!r}: expected e.g. tcp/<ground-host>:7447"
        )
    return endpoint


def _check_path(what: str, path: str) -> str:
    if not path or not _PATH.match(path) or ".." in path.split("/"):
        raise DeployError(
            f"{what} {path!r} is not allowed: use letters, digits and _ . / + - without '..'"
        )
    return path


def base_dependencies(pyproject_text: str) -> tuple[str, ...]:
    """The ``[project].dependencies`` of a ``pyproject.toml``: what the onboard computer needs.

    The optional extras (``ground``, ``dev``) are deliberately left out: the onboard computer runs
    only the light services and may have no internet to fetch the heavy ones.
    """
    try:
        data = tomllib.loads(pyproject_text)
    except tomllib.TOMLDecodeError as exc:
        raise DeployError(f"pyproject.toml is not valid TOML: {exc}") from exc
    deps = data.get("project", {}).get("dependencies")
    if not isinstance(deps, list) or not all(isinstance(d, str) for d in deps):
        raise DeployError("pyproject.toml has no [project].dependencies list of strings")
    return tuple(deps)


@dataclass(frozen=True)
class DeployOptions:
    """Everything a deployment depends on; :func:`plan_deploy` turns it into steps."""

    target: SshTarget
    #: Local path of the profile YAML copied to the target.
    profile_file: str
    ground_router: str
    #: Project checkout (has ``pyproject.toml``) whose wheel is deployed.
    repo: str
    #: The project's base dependencies (see :func:`base_dependencies`).
    base_deps: tuple[str, ...]
    #: Local directory for the built wheel and rendered files.
    stage: str
    #: Local cache of wheelhouses, one per (deps, python, arch).
    cache: str
    #: Python tag and machine of the target, e.g. ``("cp311", "x86_64")``.
    python_tag: str
    arch: str
    #: Whether the wheelhouse is for this machine's interpreter (else a binary-only download).
    native: bool = True
    local_python: str = "python3"
    remote_python: str = "python3"
    prefix: str = DEFAULT_PREFIX
    init: str = "auto"
    service: str = "onboard"
    vehicle: str = "uav1"
    #: Dedicated system user of the systemd unit (the launcher runs as the deploying user).
    service_user: str = SERVICE_USER
    connect_timeout_s: int = 10
    #: Local paths of the TLS material to ship under mtls: ``(ca, cert, key)``; None: plain.
    tls_files: tuple[str, str, str] | None = None
    #: Zenoh's rx message limit written into the client config (bytes; 0: Zenoh's default).
    max_rx_bytes: int = 0
    command_timeout_s: int = 900
    build_timeout_s: int = 1800
    extra_args: tuple[str, ...] = field(default_factory=tuple)
    #: The profile's MAVLink signing key (64 hex digits) to install on the target with mode
    #: 0600, or None when the profile does not sign MAVLink.  Never printed.
    mavlink_key_hex: str | None = field(default=None, repr=False)
    #: Lock file pinning the base dependencies with hashes (deploy/requirements-onboard.lock,
    #: for CPython 3.11); when given, the wheelhouse is exactly its files, each hash-checked.
    lock: str | None = None
    #: Digest of the lock's content (part of the wheelhouse's cache key).
    lock_digest: str = ""

    def __post_init__(self) -> None:
        parse_endpoint(self.ground_router)
        _check_path("prefix", self.prefix)
        if not self.prefix.startswith("/"):
            raise DeployError(f"prefix {self.prefix!r} must be an absolute path on the target")
        _check_path("remote python", self.remote_python)
        if self.init not in INIT_SYSTEMS:
            raise DeployError(f"init {self.init!r} must be one of {', '.join(INIT_SYSTEMS)}")
        if not _USER.match(self.service_user) or self.service_user == "root":
            raise DeployError(f"invalid service user {self.service_user!r} (a system user, "
                              "never root)")
        if not _NAME.match(self.service) or not _NAME.match(self.vehicle):
            raise DeployError(f"invalid service {self.service!r} or vehicle {self.vehicle!r}")
        if not re.match(r"^cp3\d{1,2}$", self.python_tag) or not _NAME.match(self.arch):
            raise DeployError(f"invalid target python {self.python_tag!r} / arch {self.arch!r}")
        for arg in self.extra_args:
            _check_path("extra service argument", arg.replace("=", "+"))
        if not self.base_deps:
            raise DeployError("no base dependencies given")
        if self.mavlink_key_hex is not None and not re.fullmatch(r"[0-9a-f]{64}",
                                                                  self.mavlink_key_hex):
            raise DeployError("the MAVLink signing key must be 64 lowercase hex digits")

    @property
    def mavlink_key_path(self) -> str | None:
        """Where the signing key goes on the target (None: no signing)."""
        if self.mavlink_key_hex is None:
            return None
        return f"{self.prefix}/etc/security/{MAVLINK_KEY_NAME}"

    @property
    def wheelhouse(self) -> str:
        """Cache directory of the wheelhouse for these deps and this target interpreter."""
        digest = hashlib.sha256(
            "\n".join([*sorted(self.base_deps), self.python_tag, self.arch, self.lock_digest])
            .encode()
        ).hexdigest()[:12]
        return f"{self.cache}/wheelhouse-{self.python_tag}-{self.arch}-{digest}"

    @property
    def remote_stage(self) -> str:
        """Where the artefacts are copied: under the prefix, or the home when that needs root."""
        if self.init == "launcher" or self.prefix != DEFAULT_PREFIX:
            return f"{self.prefix}/stage"
        return ".cache/flexhil-deploy/stage"


@dataclass(frozen=True)
class Step:
    """One step of a deployment: run ``argv`` locally, or write ``content`` to ``write_path``."""

    name: str
    description: str
    argv: tuple[str, ...] = ()
    write_path: str | None = None
    content: str | None = None
    timeout_s: float = 60.0
    #: If set, the step is skipped when this file exists and the file is created on success.
    stamp: str | None = None
    #: File mode of ``write_path`` (created with it: a key never exists readable by others).
    mode: int = 0o644
    #: Local file whose bytes go to ``write_path`` (instead of ``content``).
    source: str | None = None
    #: Copy these top-level items of ``copy_from`` into ``copy_to`` (no ``__pycache__``).
    copy_from: str | None = None
    copy_to: str | None = None
    copy_items: tuple[str, ...] = ()

    def render(self) -> str:
        """Human-readable form for ``--dry-run``."""
        if self.write_path is not None and self.source is not None:
            return f"copy {self.source} to {self.write_path} (mode {self.mode:o})"
        if self.write_path is not None:
            return f"write {self.write_path}"
        if self.copy_from is not None:
            return f"copy {' '.join(self.copy_items)} from {self.copy_from} to {self.copy_to}"
        return shlex.join(self.argv)


#: Where the installer puts the TLS material on the target, under the prefix.
REMOTE_SECURITY_DIR = "etc/security"


def remote_tls_paths(opts: DeployOptions) -> tuple[str, str, str]:
    """``(ca, cert, key)`` paths on the target."""
    d = f"{opts.prefix}/{REMOTE_SECURITY_DIR}"
    return f"{d}/ca.pem", f"{d}/identity.pem", f"{d}/identity.key"


def service_command(opts: DeployOptions) -> list[str]:
    """Command line the installed service runs on the target (systemd ``ExecStart``).

    The deployed Zenoh client config (``<prefix>/etc/zenoh-client.json5``: the router, and under
    mtls the certificate and key) is what the service loads.
    """
    return [
        f"{opts.prefix}/venv/bin/flexhil",
        opts.service,
        "--profile",
        f"{opts.prefix}/etc/profile.yaml",
        "--vehicle",
        opts.vehicle,
        "--zenoh-config",
        f"{opts.prefix}/etc/zenoh-client.json5",
        "--mode",
        "client",
        "--connect",
        opts.ground_router,
        *(["--set", f"mavlink_signing.key_file={opts.mavlink_key_path}"]
          if opts.mavlink_key_path else []),
        *opts.extra_args,
    ]


def strip_json5_comments(text: str) -> str:
    """Drop ``//`` line comments outside strings, so our json5 templates parse as JSON."""
    out: list[str] = []
    for line in text.splitlines():
        in_str = False
        cut = len(line)
        i = 0
        while i < len(line):
            c = line[i]
            if c == "\\" and in_str:
                i += 2
                continue
            if c == '"':
                in_str = not in_str
            elif not in_str and line.startswith("//", i):
                cut = i
                break
            i += 1
        out.append(line[:cut])
    return "\n".join(out)


def render_zenoh_client(template: str, ground_router: str,
                        tls: tuple[str, str, str] | None = None, max_rx_bytes: int = 0) -> str:
    """The onboard Zenoh client config: the template with ``connect`` set to the ground router.

    Parameters
    ----------
    template
        Text of ``deploy/zenoh/onboard-client.json5`` (JSON plus ``//`` comments).
    ground_router
        Endpoint of the ground station's router, e.g. ``tcp/192.168.8.10:7447``.
    tls
        ``(ca, cert, key)`` paths on the target: mutual TLS with this identity.
    max_rx_bytes
        Zenoh's rx message limit (0: keep the template's).
    """
    try:
        cfg = json.loads(strip_json5_comments(template))
    except json.JSONDecodeError as exc:
        raise DeployError(f"Zenoh client template is not valid JSON with comments: {exc}") from exc
    if not isinstance(cfg, dict):
        raise DeployError("Zenoh client template must be an object")
    cfg["mode"] = "client"
    cfg.setdefault("connect", {})["endpoints"] = [parse_endpoint(ground_router)]
    link = cfg.setdefault("transport", {}).setdefault("link", {})
    if max_rx_bytes:
        link.setdefault("rx", {})["max_message_size"] = int(max_rx_bytes)
    if tls is not None:
        if not ground_router.startswith("tls/"):
            raise DeployError(f"mtls needs a tls/ ground router endpoint, got {ground_router}")
        ca, cert, key = tls
        link["tls"] = {"root_ca_certificate": ca, "connect_certificate": cert,
                       "connect_private_key": key, "enable_mtls": True,
                       "verify_name_on_connect": True, "close_link_on_expiration": True}
    header = "// flexhil onboard Zenoh client: connects to the ground station router.\n"
    return header + json.dumps(cfg, indent=2) + "\n"


def _fill(template: str, values: dict[str, str]) -> str:
    text = template
    for k, v in values.items():
        text = text.replace(f"@{k}@", v)
    left = re.findall(r"@[A-Z_]+@", text)
    if left:
        raise DeployError(f"template has unfilled placeholders: {', '.join(sorted(set(left)))}")
    return text


def render_unit(template: str, opts: DeployOptions) -> str:
    """The systemd unit ``flexhil-onboard.service`` for these options (hardened, run as
    ``opts.service_user``)."""
    user = opts.service_user
    return _fill(
        template,
        {
            "PREFIX": opts.prefix,
            "USER": user,
            "EXEC_START": " ".join(service_command(opts)),
            "SERVICE": opts.service,
        },
    )


def render_launcher(template: str, opts: DeployOptions) -> str:
    """The pid-file launcher used where there is no systemd (or with ``--prefix``)."""
    return _fill(
        template,
        {
            "PREFIX": shlex.quote(opts.prefix),
            "COMMAND": shlex.join(service_command(opts)),
            "SERVICE": opts.service,
        },
    )


def _ssh_base(t: SshTarget, connect_timeout_s: int) -> list[str]:
    opts = [
        "-o",
        "BatchMode=yes",
        "-o",
        f"ConnectTimeout={connect_timeout_s}",
        "-o",
        "ServerAliveInterval=5",
        "-o",
        "ServerAliveCountMax=3",
    ]
    if t.identity:
        opts += ["-i", t.identity, "-o", "IdentitiesOnly=yes"]
    for o in t.options:
        opts += ["-o", o]
    return opts


def _ssh(opts: DeployOptions, remote_cmd: str) -> tuple[str, ...]:
    t = opts.target
    return (
        "ssh",
        "-p",
        str(t.port),
        *_ssh_base(t, opts.connect_timeout_s),
        t.destination,
        remote_cmd,
    )


def _scp(opts: DeployOptions, sources: list[str], remote_dir: str) -> tuple[str, ...]:
    t = opts.target
    return (
        "scp",
        "-q",
        "-r",
        "-P",
        str(t.port),
        *_ssh_base(t, opts.connect_timeout_s),
        *sources,
        f"{t.destination}:{remote_dir}/",
    )


# One line of Python with double quotes only, so quoting it for the remote shell stays simple.
_PREFLIGHT = (
    'import sys, platform; got = "cp%d%d-%s" % (*sys.version_info[:2], platform.machine()); '
    'print("target python:", got, sys.executable); '
    'import importlib.util as u; '
    'sys.exit("the target python has no venv/ensurepip: install python3-venv there") '
    'if not (u.find_spec("venv") and u.find_spec("ensurepip")) else None; '
    'sys.exit("target python is " + got + " but the wheelhouse is for {want}: pass '
    '--target-python/--target-arch or --remote-python") if got != "{want}" else None'
)


def plan_deploy(
    opts: DeployOptions,
    unit_template: str,
    launcher_template: str,
    zenoh_template: str,
    installer: str,
    profile_text: str,
) -> list[Step]:
    """The ordered steps of a deployment.

    Parameters
    ----------
    opts
        Validated deployment options.
    unit_template, launcher_template, zenoh_template, installer
        Texts of ``deploy/systemd/flexhil-onboard.service``, the launcher template, the Zenoh
        client template and the remote installer script.
    profile_text
        The profile YAML copied verbatim to ``<prefix>/etc/profile.yaml``.

    Returns
    -------
    list[Step]
        Local builds, file writes into ``opts.stage``, then ssh/scp commands.
    """
    py = opts.local_python
    files = f"{opts.stage}/files"
    dist = f"{opts.stage}/dist"
    wh = opts.wheelhouse
    src = f"{opts.stage}/src"
    steps: list[Step] = [
        # Build from a copy: an in-tree build would rewrite build/ and *.egg-info in the checkout.
        Step(
            "sources",
            "copy the package sources of this checkout to the staging directory",
            copy_from=opts.repo,
            copy_to=src,
            copy_items=SOURCE_ITEMS,
        ),
        Step(
            "build-wheel",
            "build the flexhil wheel (no dependencies)",
            (py, "-m", "pip", "wheel", "--no-deps", "--quiet", "--wheel-dir", dist, src),
            timeout_s=opts.build_timeout_s,
        ),
    ]
    # The locked files (same pins and hashes as the onboard image), else the ranges of
    # pyproject.toml.
    deps: tuple[str, ...] = (("--no-deps", "--require-hashes", "-r", opts.lock) if opts.lock
                             else opts.base_deps)
    if opts.native:
        wh_argv: tuple[str, ...] = (
            py, "-m", "pip", "wheel", "--quiet", "--wheel-dir", wh, *deps,
        )
    else:
        version = f"{opts.python_tag[2]}.{opts.python_tag[3:]}"
        wh_argv = (
            py, "-m", "pip", "download", "--quiet", "--only-binary=:all:",
            "--python-version", version, "--implementation", "cp",
            # pip does not widen a manylinux tag to older ones: list what boards commonly take.
            *(x for tag in ("manylinux_2_28", "manylinux_2_17", "manylinux2014", "linux")
              for x in ("--platform", f"{tag}_{opts.arch}")),
            "--dest", wh, *deps,
        )  # fmt: skip
    steps.append(
        Step(
            "wheelhouse",
            f"wheelhouse of the base dependencies for {opts.python_tag}-{opts.arch} "
            "(cached; needs the package index only the first time)",
            wh_argv,
            timeout_s=opts.build_timeout_s,
            stamp=f"{wh}/.complete",
        )
    )
    rendered = {
        "profile.yaml": profile_text,
        "zenoh-client.json5": render_zenoh_client(
            zenoh_template, opts.ground_router,
            remote_tls_paths(opts) if opts.tls_files else None, opts.max_rx_bytes),
        UNIT_NAME: render_unit(unit_template, opts),
        LAUNCHER_NAME: render_launcher(launcher_template, opts),
        "install-onboard.sh": installer,
    }
    if opts.mavlink_key_hex is not None:
        rendered[MAVLINK_KEY_NAME] = opts.mavlink_key_hex + "\n"  # written 0600, never shown
    for name, text in rendered.items():
        steps.append(Step(f"write:{name}", f"render {name}", write_path=f"{files}/{name}",
                          content=text, mode=0o600 if name in SECRET_FILES else 0o644))
    if opts.tls_files:
        # The service's own key and certificate and the CA's certificate (never the CA's key):
        # staged 0600/0644, installed 0600/0644 under <prefix>/etc/security (0700).
        ca, cert, key = opts.tls_files
        for name, src, mode in (("ca.pem", ca, 0o644), ("identity.pem", cert, 0o644),
                                ("identity.key", key, 0o600)):
            steps.append(Step(f"copy:{name}", f"stage {name} (mode {mode:o})",
                              write_path=f"{files}/security/{name}", source=src, mode=mode))
    rs = opts.remote_stage
    preflight = _PREFLIGHT.replace("{want}", f"{opts.python_tag}-{opts.arch}")
    steps += [
        Step(
            "preflight",
            "check ssh access and that the target python matches the wheelhouse",
            _ssh(opts, shlex.join([opts.remote_python, "-c", preflight])),
            timeout_s=opts.connect_timeout_s + 30,
        ),
        Step(
            "remote-stage",
            f"create an empty staging directory {rs} on the target",
            # 0700: the staged files include the signing key until the installer moves it.
            _ssh(opts, f"rm -rf {shlex.quote(rs)} && mkdir -p -m 0700 {shlex.quote(rs)}"),
            timeout_s=opts.connect_timeout_s + 30,
        ),
        Step(
            "copy",
            "copy the wheel, the wheelhouse and the rendered files to the target",
            _scp(opts, [dist, files, wh], rs),
            timeout_s=opts.command_timeout_s,
        ),
        Step(
            "install",
            "create the virtualenv offline, install config and unit, enable and start the service",
            _ssh(
                opts,
                shlex.join([
                    "bash", f"{rs}/files/install-onboard.sh",
                    rs, opts.prefix, opts.init, opts.remote_python,
                    wh.rsplit("/", 1)[-1], str(opts.command_timeout_s), opts.service_user,
                ]),
            ),
            timeout_s=opts.command_timeout_s + 30,
        ),
    ]
    return steps
