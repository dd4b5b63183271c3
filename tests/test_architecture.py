"""The dependency direction of architecture.md, checked by reading every import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "drivers": {"zenoh", "pybullet", "rerun", "service", "virtual_bus", "dashboards"},
    "virtual_bus": {"zenoh", "rerun", "service", "dashboards"},
    "service": {"pybullet", "rerun", "virtual_bus", "dashboards"},
    "dashboards": {"pybullet", "virtual_bus", "drivers"},
}
COMPOSITION_ROOTS = ("service/cli", "service/harness")  # where the service meets the emulator


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def _files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_downward(package: str) -> None:
    bad = []
    for f in _files(package):
        rel = f.relative_to(ROOT).as_posix()
        if rel.startswith(COMPOSITION_ROOTS):
            continue
        for mod in _imports(f):
            top = mod.split(".")[0]
            if top in FORBIDDEN[package]:
                bad.append(f"{rel} imports {mod}")
    assert not bad, "\n".join(bad)


def test_dashboards_use_only_the_telemetry_schema_of_service() -> None:
    """The schema, and the one loopback rule every Zenoh participant's config must pass (session)."""
    allowed = ("service.telemetry.schema", "service.telemetry.session")
    bad = []
    for f in _files("dashboards"):
        for mod in _imports(f):
            if mod.startswith("service") and not mod.startswith(allowed):
                bad.append(f"{f.relative_to(ROOT)} imports {mod}")
    assert not bad, "\n".join(bad)


def test_pybullet_in_exactly_one_module() -> None:
    users = [f for f in _files("virtual_bus") if any(m.split(".")[0] == "pybullet" for m in _imports(f))]
    assert [f.name for f in users] == ["plant.py"]


def test_zenoh_only_in_telemetry_within_service() -> None:
    bad = [
        f.relative_to(ROOT).as_posix()
        for f in _files("service")
        if any(m.split(".")[0] == "zenoh" for m in _imports(f))
        and "service/telemetry/" not in f.as_posix()
        and not f.relative_to(ROOT).as_posix().startswith(COMPOSITION_ROOTS)
    ]
    assert not bad


def test_can_bus_constructed_in_one_function() -> None:
    callers = []
    for package in ("drivers", "virtual_bus", "service", "dashboards"):
        for f in _files(package):
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                if (
                    isinstance(node, ast.Call)
                    and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "Bus"
                    and isinstance(node.func.value, ast.Name)
                    and node.func.value.id == "can"
                ):
                    callers.append(f.relative_to(ROOT).as_posix())
    assert callers == ["drivers/bus.py"]


def test_run_does_not_import_pybullet_or_rerun() -> None:
    """`mrm-hil run` on a real robot must not pull in the emulator or the viewer."""
    import subprocess
    import sys

    code = (
        "import sys; import service.cli.run, service.daemon; "
        "bad = [m for m in ('pybullet', 'rerun', 'virtual_bus') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.parametrize(
    ("blocked", "argv", "extra"),
    [
        ("pybullet", ["emulate", "--bus", "virtual", "--duration", "0.1", "--rt-priority", "0"], "sim"),
        ("rerun", ["dashboard", "--no-viewer", "--duration", "0.1"], "dashboard"),
    ],
)
def test_a_missing_optional_dependency_names_its_extra(blocked: str, argv: list[str], extra: str) -> None:
    """pybullet, rerun and matplotlib are extras: `run` on a robot needs none of them."""
    code = (
        f"import sys; sys.modules[{blocked!r}] = None\nfrom service.cli import main\nsys.exit(main({argv!r}))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert res.returncode == 1, res.stderr
    assert f"needs {blocked}" in res.stderr and f"mrm-hil[{extra}]" in res.stderr, res.stderr
