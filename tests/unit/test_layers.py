"""Imports point one way. The core package ``fcswarm`` is layered, and the role packages sit on it:

======================  ===========================================================================
layer                   modules of ``fcswarm``
======================  ===========================================================================
0 contract              what every process agrees on: the scenario and its loaders, the graph, keys
                        and system ids, the wire and its dialect, limits, link health, fault files,
                        credentials and the operator's signature
1 results               metrics, trajectories, plots, run folders
2 runtime               a process's Zenoh session and mailbox (``bus``, ``node``, ``lifetime``)
3 plan and access       the launcher's plan (``mesh``), the router's ACL, namespaces, hardware launch
4 launch                ``launch``, ``compose``, ``monitor``
5 command               ``cli`` and ``__main__``
======================  ===========================================================================

A module imports only from its own layer or lower ones. The roles (``agent``, ``planner``, ``simworld``,
``hwbridge``) may import the contract, results and runtime, never the launcher's layers; they never import
each other, except that ``simworld`` (whose reference runner composes the agent's and the planner's code
to compare a distributed run with) may import ``agent`` and ``planner``. Only ``fcswarm.cli`` starts the
roles. A role's ``__main__`` (``python -m agent`` is ``fcswarm agent``) and its benchmark (``bench.py``,
which starts whole runs to time them) are tools, not the role, and may import anything. Lazy imports
inside functions count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ROLES = ("agent", "planner", "simworld", "hwbridge")
LAYERS = {
    0: "errors keys wire dialect limits scenario schema tomlio generate hardware topology geometry "
    "health faults credentials operator progress trajectory",
    1: "metrics plots runfolder",
    2: "bus node lifetime",
    3: "mesh acl netns hwlaunch",
    4: "launch compose monitor",
    5: "cli __main__",
}
LAYER = {m: n for n, names in LAYERS.items() for m in names.split()}
ROLE_MAY_IMPORT = {"agent": (), "planner": (), "hwbridge": (), "simworld": ("agent", "planner")}


def _modules() -> list[Path]:
    out = []
    for package in ("fcswarm", *ROLES):
        out += [p for p in (ROOT / package).rglob("*.py") if p.name != "fcswarm_v20.py"]
    return sorted(out)


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
            if node.module == "fcswarm":  # from fcswarm import bus, metrics
                names += [f"fcswarm.{a.name}" for a in node.names]
    return names


def _where(path: Path) -> tuple[str, str]:
    """(top package, fcswarm module) of a file."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return parts[0], (parts[1] if parts[0] == "fcswarm" and len(parts) > 1 else "")


def test_every_fcswarm_module_has_a_layer():
    modules = {p.stem for p in (ROOT / "fcswarm").glob("*.py")} | {"dialect"}
    modules.discard("__init__")
    assert modules == set(LAYER), (
        f"unlayered: {sorted(modules - set(LAYER))}, gone: {sorted(set(LAYER) - modules)}"
    )


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_one_way(path):
    package, module = _where(path)
    if package in ROLES and path.stem in ("__main__", "bench"):
        return  # tools that drive whole runs
    wrong = []
    for name in _imports(path):
        top, _, rest = name.partition(".")
        if top == "fcswarm" and rest:
            target = rest.split(".")[0]
            if package == "fcswarm":
                if module and module != "__init__" and LAYER[target] > LAYER[module]:
                    wrong.append(f"{name} (layer {LAYER[target]} above {LAYER[module]})")
            elif LAYER[target] > 2:
                wrong.append(f"{name} (the launcher's layer {LAYER[target]}, from a role)")
        elif top in ROLES and top != package:
            if package == "fcswarm" and module != "cli":
                wrong.append(f"{name} (only fcswarm.cli starts the roles)")
            elif package in ROLES and top not in ROLE_MAY_IMPORT[package]:
                wrong.append(f"{name} (a role imports no other role)")
    assert not wrong, wrong


@pytest.mark.parametrize("role", ["agent", "planner", "world", "hwbridge"])
def test_each_role_runs_as_python_dash_m(role):
    import subprocess
    import sys

    package = "simworld" if role == "world" else role
    r = subprocess.run(
        [sys.executable, "-m", package, "--help"], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert r.returncode == 0 and f"usage: fcswarm {role}" in r.stdout, r.stderr
