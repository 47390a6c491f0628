"""The packages' dependency arrows: swarm_common imports none of ours (and only the standard library);
agents and physics_server import swarm_common only; swarm_runtime and training import agents,
physics_server and swarm_common, never each other; physics_server and swarm_common never torch.

Checked twice: importing every module of a package in a fresh interpreter (what a user's process
loads), and every import statement in its source (also the ones inside functions, loaded later)."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("agents", "physics_server", "swarm_common", "swarm_runtime", "training")
ALLOWED = {
    "swarm_common": set(),
    "agents": {"swarm_common"},
    "physics_server": {"swarm_common"},
    "swarm_runtime": {"agents", "physics_server", "swarm_common"},
    "training": {"agents", "physics_server", "swarm_common"},
}
NO_TORCH = {"swarm_common", "physics_server"}

# Prints the top-level modules that importing every module of package argv[1] added.
_IMPORT_ALL = """
import importlib, json, pkgutil, sys
before = {name.split(".")[0] for name in sys.modules}
package = importlib.import_module(sys.argv[1])
for info in pkgutil.walk_packages(package.__path__, sys.argv[1] + "."):
    importlib.import_module(info.name)
print(json.dumps(sorted({name.split(".")[0] for name in sys.modules} - before)))
"""


def _forbidden(package: str, loaded: set[str]) -> set[str]:
    ours = {name for name in loaded if name in OURS} - {package} - ALLOWED[package]
    torch = {"torch"} & loaded if package in NO_TORCH else set()
    foreign = {name for name in loaded - {package} if name not in sys.stdlib_module_names} \
        if package == "swarm_common" else set()
    return ours | torch | foreign


def test_importing_every_module_of_a_package_loads_only_what_it_may():
    # one interpreter per package, all at once: the slowest (training, torch) sets the time
    procs = {package: subprocess.Popen([sys.executable, "-c", _IMPORT_ALL, package], cwd=ROOT, text=True,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE) for package in OURS}
    bad = {}
    for package, proc in procs.items():
        out, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, f"importing all of {package} failed: {err.strip().splitlines()[-1:]}"
        loaded = set(json.loads(out.strip().splitlines()[-1]))
        if _forbidden(package, loaded):
            bad[package] = sorted(_forbidden(package, loaded))
    assert not bad, f"packages loaded what their arrows forbid: {bad}"


def _imported_top_levels(source: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(source.read_text(), str(source))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", OURS)
def test_no_import_statement_crosses_a_forbidden_arrow(package):
    bad = {}
    for source in sorted((ROOT / package).rglob("*.py")):
        forbidden = _forbidden(package, _imported_top_levels(source))
        if forbidden:
            bad[str(source.relative_to(ROOT))] = sorted(forbidden)
    assert not bad, f"{package} imports what its arrows forbid: {bad}"
