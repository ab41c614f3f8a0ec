"""The wheel installs and runs on its own: build a wheel of the checkout, install it (not editable) into a
fresh virtual environment without this one's site-packages and run the shipped commands from a folder
outside the checkout, so nothing can come from the source tree.

This is the check an editable install (``pip install -e``, what ``dev.sh`` and the rest of the suite
use) cannot make: a subpackage or data file left out of the wheel (once ``fcswarm.protocol.dialect`` and
``simworld.cfemu``) still imports from the checkout there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("fcswarm", "agent", "planner", "simworld", "hwbridge")
# what a build never needs and a wheel must never pick up from a working checkout
NOT_SOURCE = shutil.ignore_patterns(
    ".git", ".venv", "venv", "build", "dist", "runs", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis"
)
BUILD_TIMEOUT = 600  # s: pip may fetch setuptools for the isolated build and the dependencies
RUN_TIMEOUT = 240  # s: each command below finishes in seconds


@dataclass
class Installed:
    src: Path  # the copy of the checkout the wheel was built from
    wheel: Path
    venv: Path
    python: Path
    fcswarm: Path
    cwd: Path  # outside the checkout
    env: dict[str, str]

    def run(self, *args: str | Path, timeout: float = RUN_TIMEOUT) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [str(a) for a in args],
            cwd=self.cwd,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )


def _check(r: subprocess.CompletedProcess[str]) -> subprocess.CompletedProcess[str]:
    assert r.returncode == 0, (
        f"{r.args} exited {r.returncode}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}"
    )
    return r


def _bin(venv: Path, name: str) -> Path:
    return venv / ("Scripts" if os.name == "nt" else "bin") / (name + (".exe" if os.name == "nt" else ""))


def _inside(path: Path, folder: Path) -> bool:
    return path.resolve().is_relative_to(folder.resolve())


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Installed]:
    root = tmp_path_factory.mktemp("install")
    assert not _inside(root, REPO), f"{root}: the temporary folder must be outside the checkout {REPO}"
    # build from a copy of the checkout: the build writes build/ and *.egg-info/ next to its sources, and
    # a stale egg-info's SOURCES.txt could put files into the wheel that the configuration leaves out
    src = root / "src"
    shutil.copytree(REPO, src, ignore=NOT_SOURCE, symlinks=True)
    dist = root / "dist"
    clean = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")
    }
    _check(
        subprocess.run(
            [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(dist), str(src)],
            cwd=root,
            env=clean,
            capture_output=True,
            text=True,
            timeout=BUILD_TIMEOUT,
            check=False,
        )
    )
    (wheel,) = dist.glob("fcswarm-*.whl")
    venv = root / "venv"
    _check(
        subprocess.run(
            [sys.executable, "-m", "venv", str(venv)],  # no --system-site-packages
            cwd=root,
            env=clean,
            capture_output=True,
            text=True,
            timeout=RUN_TIMEOUT,
            check=False,
        )
    )
    python = _bin(venv, "python")
    env = {**clean, "VIRTUAL_ENV": str(venv), "PATH": f"{python.parent}{os.pathsep}{clean.get('PATH', '')}"}
    _check(
        subprocess.run(
            [str(python), "-m", "pip", "install", "--quiet", str(wheel)],
            cwd=root,
            env=env,
            capture_output=True,
            text=True,
            timeout=BUILD_TIMEOUT,
            check=False,
        )
    )
    cwd = root / "work"
    cwd.mkdir()
    yield Installed(src, wheel, venv, python, _bin(venv, "fcswarm"), cwd, env)
    shutil.rmtree(venv, ignore_errors=True)  # a few hundred MB (numpy, scipy, matplotlib, zenoh)
    shutil.rmtree(src, ignore_errors=True)


def test_the_wheel_holds_every_package_and_data_file_and_no_tests(installed: Installed) -> None:
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    assert not [n for n in names if n.split("/")[0] == "tests"]
    assert "fcswarm/protocol/dialect/fcswarm.xml" in names
    assert "fcswarm/protocol/dialect/fcswarm_v20.py" in names
    assert {"experiment1", "experiment2", "paper-sim", "pillars"} <= {
        Path(n).stem for n in names if n.startswith("fcswarm/scenarios/") and n.endswith(".toml")
    }
    # every file of the packages' folders in the tree the wheel was built from (the copy, not the live
    # checkout, which may change meanwhile), so no new subpackage or data file can be forgotten again
    expected = {
        path.relative_to(installed.src).as_posix()
        for top in PACKAGES
        for path in (installed.src / top).rglob("*")
        if path.is_file() and "__pycache__" not in path.parts and path.suffix not in (".pyc", ".pyo")
    }
    assert sorted(expected - names) == []


def test_the_installed_package_comes_from_the_fresh_environment(installed: Installed) -> None:
    code = (
        "import json, fcswarm, fcswarm.protocol.wire, fcswarm.protocol.dialect, simworld.cfemu, agent, planner, hwbridge\n"
        "from importlib import metadata, util\n"
        "mods = [fcswarm, fcswarm.protocol.wire, fcswarm.protocol.dialect, simworld.cfemu, agent, planner, hwbridge]\n"
        "print(json.dumps({'files': [m.__file__ for m in mods], 'xml': str(fcswarm.protocol.dialect.XML),\n"
        "    'xml_ok': fcswarm.protocol.dialect.XML.is_file(), 'tests': util.find_spec('tests') is not None,\n"
        "    'direct_url': metadata.distribution('fcswarm').read_text('direct_url.json') or '{}'}))\n"
    )
    info = json.loads(_check(installed.run(installed.python, "-c", code)).stdout)
    for path in [*info["files"], info["xml"]]:
        assert _inside(Path(path), installed.venv), f"{path}: not from the fresh environment"
        assert not _inside(Path(path), REPO), f"{path}: imported from the checkout"
    assert info["xml_ok"], "the dialect's fcswarm.xml is not installed"
    assert not info["tests"], "a 'tests' package is importable from the installed environment"
    assert "editable" not in json.loads(info["direct_url"]).get("dir_info", {})


def test_scenarios_lists_the_shipped_scenarios(installed: Installed) -> None:
    out = _check(installed.run(installed.fcswarm, "scenarios")).stdout
    for name in ("experiment1", "experiment2", "paper-sim", "pillars"):
        assert name in out


def test_simulate_writes_a_run_folder(installed: Installed) -> None:
    out = installed.cwd / "simulate"
    _check(
        installed.run(installed.fcswarm, "simulate", "experiment1", "--set", "run.duration=2", "--out", out)
    )
    assert json.loads((out / "metrics.json").read_text())["scenario"] == "experiment1"


def test_launch_runs_the_processes_and_writes_a_run_folder(installed: Installed) -> None:
    """World, planner and agents as processes (``python -m fcswarm`` of the fresh environment); the goal
    radius is widened so that a 1 s mission counts as reached and the exit code is 0."""
    out = installed.cwd / "launch"
    _check(
        installed.run(
            installed.fcswarm,
            "launch",
            "experiment1",
            "--set",
            "run.duration=1",
            "--set",
            "goal.radius=50",
            "--out",
            out,
        )
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenario"] == "experiment1" and metrics["goal_reached"]
    assert (out / "links.json").is_file()
