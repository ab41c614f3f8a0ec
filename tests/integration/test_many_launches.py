"""Fifty launches at once on one host: each reserves its ports host-wide for its whole life
(``fcswarm/runtime/ports.py``), so no two running at the same time listen on the same one."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from fcswarm.config.generate import sphere_swarm
from fcswarm.config.scenario import to_toml

LAUNCHES = 50


@pytest.mark.slow
def test_fifty_parallel_launches_never_share_a_port(tmp_path):
    scenario = tmp_path / "pair.toml"
    scenario.write_text(to_toml(sphere_swarm(2, neighbours=1, duration=0.3)))
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    outs = [tmp_path / f"run{k}" for k in range(LAUNCHES)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "fcswarm", "launch", str(scenario), "--no-plots", "--out", str(out)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        for out in outs
    ]
    deadline = time.monotonic() + 600
    failed = []
    try:
        for out, proc in zip(outs, procs, strict=True):
            stdout, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
            if proc.returncode != 0:
                failed.append(f"{out.name}: exit {proc.returncode}: {stdout.decode()[-400:]}")
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert not failed, "\n".join(failed)  # a port taken twice at once fails a bind: that launch exits 2
    for out in outs:
        endpoints = json.loads((out / "plan.json").read_text())["endpoints"]
        assert len(set(endpoints.values())) == len(endpoints) == 5, (
            out.name
        )  # launcher, world, planner, 2 agents
        for log in (out / "logs").glob("*.log"):
            assert "Address already in use" not in log.read_text(errors="replace"), f"{out.name}/{log.name}"
    # (a port may serve two launches one after the other: each holds its ports only while it runs)
