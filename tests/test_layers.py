"""The layers of docs/architecture.md hold: import-linter's contracts in pyproject.toml.

vehicle/ at the bottom, channels/ above it, mocap/ and dashboard/ beside each other above that,
arena/ on top; no cycles between the modules or sub-packages of any package; the models and the
simulator never import Zenoh or the browser.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINT = [sys.executable, "-c", "from importlinter.cli import lint_imports_command as m; m()"]


def lint(cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*LINT, "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120
    )


def test_the_layer_contracts_hold():
    r = lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "3 kept, 0 broken" in r.stdout, r.stdout


def test_an_upward_import_breaks_a_contract_and_is_named(tmp_path):
    """The same contracts on a tree where vehicle/ imports arena/ and arena/ imports itself in a
    loop: lint-imports fails and names both imports."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    for pkg in config["root_packages"]:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    for contract in config["contracts"]:  # the modules a contract names must exist
        for name in contract.get("source_modules", []):
            path = tmp_path.joinpath(*name.split("."))
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                (path.parent / "__init__.py").touch()
                path.with_suffix(".py").touch()
    (tmp_path / "arena" / "sim.py").write_text("from arena import ground\n")
    (tmp_path / "arena" / "ground.py").write_text("from arena import sim\n")
    (tmp_path / "vehicle" / "plant.py").write_text("import arena.sim\n")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    r = subprocess.run(
        [*LINT, "--no-cache"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"},
    )
    out = r.stdout + r.stderr
    assert r.returncode != 0, out
    assert "vehicle.plant -> arena.sim" in out, out
    assert "No cycles are allowed in arena" in out and ".sim -> .ground" in out, out
