"""House rules that a machine can check: pure cores, no prints in cores, future annotations."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
FORBIDDEN_IN_CORE = {"zenoh", "pybullet", "pymavlink"}
SOURCES = sorted(p for d in ("common", "services", "bench") for p in (REPO / d).rglob("*.py"))
CORES = [p for p in SOURCES if "core" in p.relative_to(REPO).parts[:3]]


def _imports(tree: ast.AST) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def test_there_are_cores_to_check() -> None:
    assert CORES, "no services/*/core modules found"


@pytest.mark.parametrize("path", CORES, ids=lambda p: str(p.relative_to(REPO)))
def test_cores_import_no_io_library(path: Path) -> None:
    tree = ast.parse(path.read_text(), filename=str(path))
    bad = _imports(tree) & FORBIDDEN_IN_CORE
    assert not bad, f"{path} imports {bad}: cores stay pure (numpy in, numpy out)"


@pytest.mark.parametrize("path", CORES, ids=lambda p: str(p.relative_to(REPO)))
def test_cores_neither_print_nor_exit(path: Path) -> None:
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            assert node.func.id not in ("print", "exit"), f"{path}:{node.lineno} {node.func.id}"
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            if isinstance(f.value, ast.Name) and f.value.id == "sys" and f.attr == "exit":
                raise AssertionError(f"{path}:{node.lineno} sys.exit in a core")


@pytest.mark.parametrize("path", [p for p in SOURCES if p.stat().st_size > 0],
                         ids=lambda p: str(p.relative_to(REPO)))
def test_future_annotations(path: Path) -> None:
    tree = ast.parse(path.read_text(), filename=str(path))
    body = [n for n in tree.body if not (isinstance(n, ast.Expr) and isinstance(n.value,
                                                                                ast.Constant))]
    if not body:
        return  # docstring-only package marker
    assert any(isinstance(n, ast.ImportFrom) and n.module == "__future__" for n in tree.body), (
        f"{path} lacks 'from __future__ import annotations'"
    )


def test_ruff_clean() -> None:
    import shutil
    import subprocess
    import sys

    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    out = subprocess.run([ruff, "check", "common", "services", "bench", "tests"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-1000:]
