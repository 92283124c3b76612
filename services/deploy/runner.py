"""Run a planned onboard deployment: read templates from the checkout, execute the steps.

The plan itself is pure (:mod:`services.deploy.core.plan`); this module does the I/O: it finds
the checkout, reads the templates and the profile, and runs each step as a subprocess with a
deadline, failing with a :class:`~common.errors.DeployError` that names the step.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import stat
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common.errors import DeployError
from services.deploy.core.plan import (
    LAUNCHER_NAME,
    DeployOptions,
    Step,
    base_dependencies,
    parse_endpoint,
    plan_deploy,
)

log = logging.getLogger(__name__)

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parents[1]
DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "flexhil"
EXECUTABLE = {LAUNCHER_NAME, "install-onboard.sh"}


@dataclass(frozen=True)
class Templates:
    """Texts the plan renders: unit, launcher, Zenoh client config, remote installer."""

    unit: str
    launcher: str
    zenoh: str
    installer: str


def checkout_root(repo: Path = REPO_ROOT) -> Path:
    """The project checkout a deployment builds from, or DeployError if this is no checkout."""
    if not (repo / "pyproject.toml").is_file() or not (repo / "deploy").is_dir():
        raise DeployError(
            f"{repo} is not a flexhil source checkout (pyproject.toml and deploy/ are needed "
            "to build the wheel): run flexhil deploy from a clone of the repository"
        )
    return repo


def load_templates(repo: Path) -> Templates:
    """Read the deployment templates from the checkout."""
    paths = {
        "unit": repo / "deploy" / "systemd" / "flexhil-onboard.service",
        "launcher": PACKAGE_DIR / "remote" / "flexhil-onboard-launch.sh",
        "zenoh": repo / "deploy" / "zenoh" / "onboard-client.json5",
        "installer": PACKAGE_DIR / "remote" / "install-onboard.sh",
    }
    texts: dict[str, str] = {}
    for k, p in paths.items():
        try:
            texts[k] = p.read_text()
        except OSError as exc:
            raise DeployError(f"cannot read deployment template {p}: {exc}") from None
    return Templates(**texts)


def resolve_profile(profile: str, dry_run: bool = False
                    ) -> tuple[Path, str, str | None, str, str | None]:
    """Path and text of a profile, validated by the project's loader.

    Returns
    -------
    tuple
        ``(path, yaml_text, default_router, vehicle, mavlink_key_hex)`` where
        ``default_router`` is ``tcp/<hosts.ground.address>:7447`` (``tls/`` under security
        mode mtls) when the profile names a ground host, and ``mavlink_key_hex`` the profile's
        MAVLink signing key (created here on first use, as ``flexhil up`` does; a dry run
        creates nothing and plans with zeros) when it signs MAVLink, else None.
    """
    from common.config import load_profile, resolve_profile_path

    path = resolve_profile_path(profile)
    prof = load_profile(path)
    ground = prof.hosts.get("ground")
    scheme = "tls" if prof.security.mode == "mtls" else "tcp"
    router = f"{scheme}/{ground.address}:{prof.security.port}" if ground is not None else None
    key_hex = None
    if prof.mavlink_signing.enabled:
        from services.protocols.mavlink_signing import KEY_BYTES, ensure_key, key_path

        if dry_run and not key_path(prof).exists():
            return path, path.read_text(), router, prof.vehicle, "00" * KEY_BYTES
        key, created = ensure_key(key_path(prof))
        key_hex = key.hex()
        log.info("MAVLink signing key %s%s shipped to the target", key_path(prof),
                 " (created)" if created else "")
    return path, path.read_text(), router, prof.vehicle, key_hex


def tls_material(profile: str, service: str, vehicle: str | None
                 ) -> tuple[tuple[str, str, str] | None, int]:
    """``((ca, cert, key), max_rx_bytes)`` of the deployed service under mtls, else
    ``(None, 0)``; the material is created on first use (``flexhil security init``)."""
    from common import security
    from common.config import load_profile, resolve_profile_path

    prof = load_profile(resolve_profile_path(profile))
    if prof.security.mode != "mtls":
        return None, 0
    veh = vehicle or prof.vehicle
    m = security.ensure_material(prof, vehicle=veh)
    cn = security.common_name(service, veh)
    security.client_config_path(prof, service, veh)  # exists, key 0600
    ident = next(i for i in security.identities(prof.catalog, veh) if i.name == service)
    return (str(m.ca), str(m.cert(cn)), str(m.key(cn))), ident.max_rx_bytes


def native_tag() -> tuple[str, str]:
    """``("cp311", "x86_64")`` for the interpreter running this."""
    return f"cp{sys.version_info[0]}{sys.version_info[1]}", platform.machine()


def build_options(
    target_spec: str,
    *,
    profile: str,
    ground_router: str | None,
    stage: Path,
    prefix: str | None = None,
    init: str | None = None,
    port: int = 22,
    identity: str | None = None,
    ssh_options: tuple[str, ...] = (),
    remote_python: str = "python3",
    service: str = "onboard",
    vehicle: str | None = None,
    cache: Path = DEFAULT_CACHE,
    target_python: str | None = None,
    target_arch: str | None = None,
    connect_timeout_s: int = 10,
    extra_args: tuple[str, ...] = (),
    dry_run: bool = False,
) -> tuple[DeployOptions, Templates, str]:
    """Validated options, the templates and the profile text for a deployment."""
    from services.deploy.core.plan import DEFAULT_PREFIX, parse_target

    repo = checkout_root()
    try:
        pyproject = (repo / "pyproject.toml").read_text()
    except OSError as exc:
        raise DeployError(f"cannot read {repo / 'pyproject.toml'}: {exc}") from None
    profile_path, profile_text, default_router, prof_vehicle, key_hex = resolve_profile(
        profile, dry_run)
    router = ground_router or default_router
    if router is None:
        raise DeployError("no --ground-router given and the profile names no ground host")
    parse_endpoint(router)
    tls, max_rx = tls_material(str(profile_path), service, vehicle or prof_vehicle)
    if tls is not None and router.startswith("tcp/"):
        router = "tls/" + router[4:]
    tag, arch = native_tag()
    native = True
    if target_python or target_arch:
        want_tag = f"cp{(target_python or f'{sys.version_info[0]}.{sys.version_info[1]}')}"
        want_tag = want_tag.replace(".", "")
        want_arch = target_arch or arch
        native = (want_tag, want_arch) == (tag, arch)
        tag, arch = want_tag, want_arch
    # The lock pins CPython 3.11's resolution (the onboard image's); other interpreters get
    # pyproject's ranges.
    lock_path = repo / "deploy" / "requirements-onboard.lock"
    lock = str(lock_path) if tag == "cp311" and lock_path.is_file() else None
    opts = DeployOptions(
        target=parse_target(target_spec, port=port, identity=identity, options=ssh_options),
        lock=lock,
        lock_digest=hashlib.sha256(lock_path.read_bytes()).hexdigest() if lock else "",
        profile_file=str(profile_path),
        ground_router=router,
        repo=str(repo),
        base_deps=base_dependencies(pyproject),
        stage=str(stage),
        cache=str(cache),
        python_tag=tag,
        arch=arch,
        native=native,
        local_python=sys.executable,
        remote_python=remote_python,
        prefix=prefix or DEFAULT_PREFIX,
        init=init or ("launcher" if prefix else "auto"),
        service=service,
        vehicle=vehicle or prof_vehicle,
        connect_timeout_s=connect_timeout_s,
        extra_args=extra_args,
        mavlink_key_hex=key_hex,
        tls_files=tls,
        max_rx_bytes=max_rx,
    )
    return opts, load_templates(repo), profile_text


def plan(opts: DeployOptions, templates: Templates, profile_text: str) -> list[Step]:
    """The steps of a deployment (see :func:`services.deploy.core.plan.plan_deploy`)."""
    return plan_deploy(
        opts,
        unit_template=templates.unit,
        launcher_template=templates.launcher,
        zenoh_template=templates.zenoh,
        installer=templates.installer,
        profile_text=profile_text,
    )


def _copy_items(src: Path, dst: Path, items: tuple[str, ...], step: str) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    try:
        dst.mkdir(parents=True, exist_ok=True)
        for item in items:
            s = src / item
            if s.is_dir():
                shutil.copytree(s, dst / item, ignore=ignore, dirs_exist_ok=True)
            else:
                shutil.copy2(s, dst / item)
    except OSError as exc:
        raise DeployError(f"step {step}: cannot copy {src} to {dst}: {exc}") from None


def run_steps(steps: list[Step], echo: Callable[[str], None] = log.info) -> None:
    """Execute the steps in order; stop at the first failure with a DeployError naming it."""
    for i, step in enumerate(steps, 1):
        head = f"[{i}/{len(steps)}] {step.name}: {step.description}"
        if step.stamp and Path(step.stamp).exists():
            echo(f"{head} (cached, skipped)")
            continue
        echo(head)
        if step.copy_from is not None and step.copy_to is not None:
            _copy_items(Path(step.copy_from), Path(step.copy_to), step.copy_items, step.name)
            continue
        if step.write_path is not None:
            path = Path(step.write_path)
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                data = (Path(step.source).read_bytes() if step.source is not None
                        else (step.content or "").encode())
                # Created with its final mode: a key is never readable by others, not briefly.
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, step.mode)
                try:
                    os.write(fd, data)
                finally:
                    os.close(fd)
                os.chmod(path, step.mode)
                if path.name in EXECUTABLE:
                    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
            except OSError as exc:
                raise DeployError(f"step {step.name}: cannot write {path}: {exc}") from None
            continue
        try:
            proc = subprocess.run(list(step.argv), timeout=step.timeout_s, stdin=subprocess.DEVNULL,
                                  check=False)
        except subprocess.TimeoutExpired:
            raise DeployError(
                f"step {step.name} did not finish within {step.timeout_s:.0f} s: {step.render()}"
            ) from None
        except OSError as exc:
            raise DeployError(f"step {step.name} could not run {step.argv[0]!r}: {exc}") from None
        if proc.returncode != 0:
            raise DeployError(
                f"step {step.name} failed with exit status {proc.returncode}: {step.render()}"
            )
        if step.stamp:
            Path(step.stamp).parent.mkdir(parents=True, exist_ok=True)
            Path(step.stamp).write_text("ok\n")
