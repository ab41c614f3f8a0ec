"""Imports point one way. The core package ``fcswarm`` is grouped into layers, one subpackage each, and
the role packages sit on it:

=====  ==============  ================================================================================
layer  package         what it holds
=====  ==============  ================================================================================
0      ``errors``      the one-line errors every layer raises
1      ``config``      the scenario: schema, TOML, validation, generated swarms, the [hardware] section
2      ``graph``       eq. (2), Assumption 1, Lemma 1, W, hull geometry
3      ``protocol``    keys and system ids, the MAVLink codec and dialect, the bodies' command bound and step
4      ``security``    credentials, the router's ACL, the operator's scenario signature
5      ``results``     trajectories, metrics, plots, run folders, the progress line
6      ``runtime``     one process on the swarm: session, mailbox, records, link health, faults, lifetime
7      ``launcher``    whole runs: the plan, launch and collect, hardware start-up, compose, status
8      ``cli``         the ``fcswarm`` command
=====  ==============  ================================================================================

A module imports only from its own layer or lower ones. The roles (``agent``, ``planner``, ``simworld``,
``hwbridge``) may import up to the runtime, never the launcher or the command; they never import each
other, except that ``simworld`` (whose reference runner composes the agent's and the planner's code to
compare a distributed run with) may import ``agent`` and ``planner``. Only ``fcswarm.cli`` starts the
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
ORDER = ("errors", "config", "graph", "protocol", "security", "results", "runtime", "launcher", "cli")
LAYER = {name: n for n, name in enumerate(ORDER)} | {"__main__": len(ORDER), "__init__": 0}
RUNTIME = LAYER["runtime"]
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


def test_fcswarm_is_its_layers():
    top = {p.stem for p in (ROOT / "fcswarm").glob("*.py")}
    packages = {p.name for p in (ROOT / "fcswarm").iterdir() if (p / "__init__.py").exists()}
    assert top == {"__init__", "__main__", "cli", "errors"}, "a module outside the layers"
    assert packages - {"scenarios"} == set(ORDER) - {"errors", "cli"}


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
            if target == "scenarios":
                continue  # the shipped scenario files, data
            if package == "fcswarm":
                if module and LAYER[target] > LAYER[module]:
                    wrong.append(f"{name} ({target} is above {module})")
            elif LAYER[target] > RUNTIME:
                wrong.append(f"{name} ({target} is above the runtime, from a role)")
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
