"""``fcswarm compose``: a docker-compose file for a router-profile lockstep run.

One service per process: the Zenoh router (the eclipse/zenoh image, pinned to the Zenoh release fcswarm
is built against), the world, the planner and one per agent, all from the image ``deploy/Dockerfile``
builds, sharing the run folder as a volume. Frames are signed with a swarm key written to
``secrets/swarm.key`` ($FCSWARM_SWARM_KEY if set, else a new one). The file is written as JSON, which is
valid YAML.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from fcswarm.keys import swarm_name
from fcswarm.mesh import ROUTER, command, make_plan, write_plan
from fcswarm.runfolder import new_folder
from fcswarm.scenario import Scenario, to_toml
from fcswarm.topology import analyse
from fcswarm.wire import load_key, new_key, write_key

ZENOH_IMAGE = "eclipse/zenoh:1.10.2"
ROUTER_ENDPOINT = "tcp/router:7447"
RUN = "/run"


def compose(s: Scenario, out: str | None, repo: Path) -> Path:
    """Write docker-compose.yml, scenario.toml and plan.json into a new folder; returns the folder."""
    s = s.with_controller(acceleration_feedback="delayed")
    analyse(s)
    folder = new_folder(out, f"{s.name}-compose")
    swarm = swarm_name(s.name, "-compose")
    (folder / "scenario.toml").write_text(to_toml(s), encoding="utf-8")
    (folder / "logs").mkdir(exist_ok=True)
    plan = make_plan(s, monitored=False, profile="router")
    write_plan(folder, plan, swarm, "lockstep")
    (folder / "secrets").mkdir(mode=0o700, exist_ok=True)
    write_key(folder / "secrets" / "swarm.key", load_key() or new_key())  # signing: on for the router profile
    local_router = plan.endpoint(ROUTER)
    services: dict[str, Any] = {
        ROUTER: {
            "image": ZENOH_IMAGE,
            "command": ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"],
        }
    }
    context = (
        Path(*[".."] * len(folder.resolve().relative_to(repo.resolve()).parts))
        if _inside(folder, repo)
        else repo.resolve()
    )
    for name in plan.processes:
        if name == ROUTER:
            continue
        cmd = command(
            plan,
            name,
            Path(RUN) / "scenario.toml",
            swarm,
            Path(RUN),
            "lockstep",
            Path(RUN) / "secrets" / "swarm.key",
        )
        cmd = ["fcswarm", *cmd[3:]] if cmd[:3] == [sys.executable, "-m", "fcswarm"] else cmd
        services[name] = {
            "image": "fcswarm:local",
            "build": {"context": str(context), "dockerfile": "deploy/Dockerfile"},
            "command": [ROUTER_ENDPOINT if part == local_router else part for part in cmd],
            "volumes": [f"./:{RUN}"],
            "depends_on": [ROUTER],
        }
    doc = {"name": f"fcswarm-{s.name}", "services": services}
    (folder / "docker-compose.yml").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return folder


def _inside(folder: Path, repo: Path) -> bool:
    try:
        folder.resolve().relative_to(repo.resolve())
        return True
    except ValueError:
        return False
