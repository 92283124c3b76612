"""Service specs: one per service package, listed in the registry, and true to the code.

The topic roles of a spec will become Zenoh access rules, so they are checked against the bus
calls each service package actually makes (``publish``/``publisher``/``subscribe``/
``queryable``/``get`` with a literal topic; a pose topic picked by the profile counts as all
pose topics).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import typer

from common import topics
from common.config import load_profile
from common.errors import ConfigError
from common.spec import ALL_TOPICS, Catalog, ServiceSpec
from services.registry import REGISTRY

REPO = Path(__file__).resolve().parents[2]
SERVICES_DIR = REPO / "services"
ROLE_OF_CALL = {"publish": "publishes", "publisher": "publishes", "subscribe": "subscribes",
                "queryable": "answers", "get": "queries"}


SHARED = ("vehicle", "navigation", "protocols")


def _shell_files(package: Path) -> set[Path]:
    """The package's shell modules, plus the shared-layer shells they import (whose bus calls
    the service makes, e.g. the navigation base every planner subclasses)."""
    files = {p for p in package.rglob("*.py")
             if p.relative_to(package).parts[0] != "core"
             and p.name not in ("spec.py", "cli.py", "params.py")}
    for path in list(files):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                parts = node.module.split(".")
                if len(parts) >= 3 and parts[0] == "services" and parts[1] in SHARED \
                        and parts[2] != "core":
                    mod = SERVICES_DIR.joinpath(*parts[1:])
                    files.add(mod.with_suffix(".py") if mod.with_suffix(".py").exists()
                              else mod / "__init__.py")
    return files


def _bus_calls(package: Path) -> dict[str, set[str]]:
    """Topic roles of the literal bus calls a service makes (cores and CLI excluded)."""
    found: dict[str, set[str]] = {r: set() for r in ROLE_OF_CALL.values()}
    for path in sorted(_shell_files(package)):
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr in ROLE_OF_CALL and node.args):
                continue
            role = ROLE_OF_CALL[node.func.attr]
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                if topics.find(arg.value) is not None:
                    found[role].add(arg.value)
            elif "pose_topic" in ast.unparse(arg):
                found[role].update(topics.POSES)
    return found


def _packages_with(name: str) -> set[str]:
    return {p.parent.name for p in SERVICES_DIR.glob(f"*/{name}")}


def test_every_service_package_has_a_spec_in_the_registry() -> None:
    with_spec = _packages_with("spec.py")
    assert _packages_with("service.py") <= with_spec, "a service has no spec.py"
    assert _packages_with("cli.py") - {"supervisor", "deploy"} <= with_spec
    listed = {s.name for s in REGISTRY.everyone()}
    assert listed == with_spec, "services/registry.py and the spec.py files disagree"
    for spec in REGISTRY.everyone():
        mod = __import__(f"services.{spec.name}.spec", fromlist=["SPEC"])
        assert mod.SPEC is spec


@pytest.mark.parametrize("spec", [s for s in REGISTRY.everyone() if s.built],
                         ids=lambda s: s.name)
def test_spec_roles_match_the_bus_calls(spec: ServiceSpec) -> None:
    code = _bus_calls(SERVICES_DIR / spec.name)
    if ALL_TOPICS in spec.subscribes:
        code["subscribes"].add(ALL_TOPICS)
    for role, names in code.items():
        assert set(getattr(spec, role)) == names, f"{spec.name}.{role}"


def test_sensor_services_are_declared() -> None:
    lidar = REGISTRY.get("lidar")
    # The VLP-16 driver reads UDP only: nothing from the bus reaches it but the clock.
    assert lidar.built and lidar.publishes == ("scan",) and lidar.subscribes == ()
    assert "onboard" in lidar.hosts
    assert all(s.built for s in REGISTRY.everyone())
    slam = REGISTRY.get("slam")
    assert slam.built and "pose/estimate" in slam.publishes
    assert {"scan", "imu"} <= set(slam.subscribes)


@pytest.mark.parametrize("spec", [s for s in REGISTRY if s.built], ids=lambda s: s.name)
def test_built_services_name_a_typer_app_and_params(spec: ServiceSpec) -> None:
    assert isinstance(spec.load_cli(), typer.Typer)
    assert spec.params is not None
    assert spec.help and "\n" not in spec.help


def test_profiles_place_services_where_their_spec_allows() -> None:
    from common.config import PROFILES

    for name in PROFILES:
        prof = load_profile(name, catalog=REGISTRY)
        for svc, entry in prof.services.items():
            assert entry.host in REGISTRY.get(svc).hosts, f"{name}: {svc} on {entry.host}"


def test_start_order_is_the_registry_order() -> None:
    from services.supervisor.supervisor import START_ORDER

    assert REGISTRY.names() == START_ORDER
    assert START_ORDER[-1] == "onboard"
    assert "supervisor" not in START_ORDER


def test_spec_rejects_unknown_topics_and_catalog_duplicates() -> None:
    with pytest.raises(ConfigError, match="unknown topic 'nope'"):
        ServiceSpec(name="x", help="x", publishes=("nope",))
    a = ServiceSpec(name="x", help="x")
    with pytest.raises(ConfigError, match="declared twice"):
        Catalog([a, a])
    with pytest.raises(ConfigError, match="unknown service 'y'"):
        Catalog([a]).get("y")


def test_readme_service_table_matches_the_registry() -> None:
    import re

    text = (REPO / "README.md").read_text()
    listed = set(re.findall(r"^\| `(\w+)` +\|", text, flags=re.M))
    assert listed == {s.name for s in REGISTRY if s.built}, "README's service table is stale"
