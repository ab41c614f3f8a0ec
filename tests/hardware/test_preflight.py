"""``fcswarm preflight`` and the bridge's arm check against emulated Crazyflies: experiment1's all a go (one
with a Flow deck alone); a vehicle per reason the arm check refuses a take-off, each its own NO-GO row and
the exit 1; a leader without its multi-ranger stopping a launch."""

from __future__ import annotations

import dataclasses
import math
import re

from fcswarm.config.scenario import load, to_toml
from fcswarm.launcher.hwlaunch import emulated, free_udp_base
from simworld.cfemu.server import Emulator


def _rows(out: str) -> dict[str, str]:
    return {line.split()[0]: line for line in out.splitlines() if re.match(r"^(L|F)\d\s", line)}


def test_each_reason_the_arm_check_refuses_is_a_no_go_row_and_a_non_zero_exit(fcswarm, tmp_path):
    s = load("experiment1")
    hw = s.hardware
    assert hw is not None
    without_ranger = tuple(
        dataclasses.replace(v, decks=("lighthouse",)) if v.agent == "L2" else v for v in hw.vehicles
    )
    mounted = s.replace(hardware=dataclasses.replace(hw, vehicles=without_ranger))  # what stands there
    base = free_udp_base(7)
    with Emulator(mounted, base) as emu:
        emu.vehicle("L3").variance_floor = 100.0  # the firmware's cap: no positioning system heard
        emu.vehicle("F1").vbat = 3.5
        flown = emulated(load("experiment1", ["agents.L1.position=[-0.2,0.6,0.6]"]), base)
        vehicles = tuple(  # F2's Crazyflie is switched off: nothing answers on its port
            dataclasses.replace(v, uri=f"udp://127.0.0.1:{base + 6}") if v.agent == "F2" else v
            for v in flown.hardware.vehicles
        )
        flown = flown.replace(
            hardware=dataclasses.replace(flown.hardware, vehicles=vehicles, connect_timeout=3.0)
        )
        path = tmp_path / "preflight.toml"
        path.write_text(to_toml(flown))
        r = fcswarm("preflight", str(path))
    assert r.code == 1, r.out + r.err
    rows = _rows(r.out)
    verdicts = {n: row.split()[-1] for n, row in rows.items()}
    assert verdicts == {"L1": "NO-GO", "L2": "NO-GO", "L3": "NO-GO", "L4": "go", "F1": "NO-GO", "F2": "NO-GO"}
    problems = [line for line in r.out.splitlines() if line.startswith("NO-GO ")]
    assert any(p.startswith("NO-GO L1: stands 1.00 m from its start") for p in problems), problems
    assert any("L2: no multiranger deck detected" in p and "beams" in p for p in problems), problems
    assert "MISSING multiranger" in rows["L2"]
    assert any("L3: estimator not converged" in p for p in problems), problems
    assert "NOT converged" in rows["L3"]
    assert any("F1: battery 3.50 V < hardware.min_vbat 3.7 V" in p for p in problems), problems
    assert "FAILED" in rows["F2"] and any(p.startswith("NO-GO F2 (") for p in problems), problems
    assert "Traceback" not in r.err


def test_every_emulated_vehicle_is_a_go_and_a_flow_deck_one_away_from_the_origin_reads_its_start(
    fcswarm, tmp_path
):
    """``preflight --bodies cfemu`` starts and stops its own emulated Crazyflies: experiment1's all pass,
    L1 with a Flow deck alone. A Flow deck knows only where it moved since its estimator's reset, from
    kalman.initialX/Y/Z (0 at power-on: the emulated L1 reads (0, 0) where it stands, 1.3 m from its
    start, which the start check would refuse). The bridge sets those to the scenario's start before
    the reset, so L1 reads its start: 0.00 m off."""
    s = load("experiment1")
    hw = s.hardware
    assert hw is not None
    flow = tuple(
        dataclasses.replace(v, decks=("multiranger", "flow")) if v.agent == "L1" else v for v in hw.vehicles
    )
    start = s.agent("L1").position
    assert start is not None and math.hypot(start[0], start[1]) > 1.0
    path = tmp_path / "flow.toml"
    path.write_text(to_toml(s.replace(hardware=dataclasses.replace(hw, vehicles=flow))))
    r = fcswarm("preflight", str(path), "--bodies", "cfemu")
    assert r.code == 0, r.out + r.err
    rows = _rows(r.out)
    assert set(rows) == {"L1", "L2", "L3", "L4", "F1", "F2"}, r.out
    assert all(row.rstrip().endswith(" go") for row in rows.values()), r.out
    assert all("converged" in row and "4.10 V" in row and "0.00 m off" in row for row in rows.values())
    assert all("multiranger" in rows[n] for n in ("L1", "L2", "L3", "L4")), r.out
    assert "(relative)" in rows["L1"] and "flow" in rows["L1"], rows["L1"]
    assert not any("(relative)" in rows[n] for n in ("L2", "L3", "L4", "F1", "F2"))
    assert "no Crazyradio: every link is udp://" in r.out
    assert "preflight: 6 of 6 vehicles ready to fly" in r.out


def test_a_leader_without_its_multiranger_stops_a_launch_with_one_line_naming_it(fcswarm, tmp_path):
    """The scenario lists L2's multi-ranger (one that lists none is refused at load), but the vehicle
    that answers has none: the bridge's arm check stops the launch before anything takes off."""
    s = load("experiment1")
    hw = s.hardware
    assert hw is not None
    vehicles = tuple(
        dataclasses.replace(v, decks=("lighthouse",)) if v.agent == "L2" else v for v in hw.vehicles
    )
    base = free_udp_base(6)
    with Emulator(s.replace(hardware=dataclasses.replace(hw, vehicles=vehicles)), base):
        path = tmp_path / "emulated.toml"
        path.write_text(to_toml(emulated(s, base)))
        r = fcswarm("launch", str(path), "--bodies", "hardware", "--out", str(tmp_path / "run"))
    lines = r.err.strip().splitlines()
    assert r.code != 0 and len(lines) == 1 and lines[0].startswith("fcswarm: error: "), r.err
    assert "L2: no multiranger deck detected" in lines[0], lines[0]


def test_under_motion_capture_preflight_reads_the_tracking_system_and_forwards_each_pose(fcswarm, tmp_path):
    """With motion capture (the ``mocap`` preset: the launcher's and preflight's emulator tracks the
    vehicles with an emulated QTM) preflight reads QTM through Qualisys's SDK itself and forwards the
    poses as the bridge does; the estimators, whose only position source they are, converge on them. A
    Flow-deck vehicle is tracked too, so it is no longer relative. The table's last line says what the
    tracking system gave."""
    s = load("experiment1", ["positioning.preset=mocap"])
    hw = s.hardware
    assert hw is not None
    flow = tuple(dataclasses.replace(v, decks=("flow",)) if v.agent == "F1" else v for v in hw.vehicles)
    path = tmp_path / "mocap.toml"
    path.write_text(to_toml(s.replace(hardware=dataclasses.replace(hw, vehicles=flow))))
    r = fcswarm("preflight", str(path), "--bodies", "cfemu")
    assert r.code == 0, r.out + r.err
    rows = _rows(r.out)
    assert all(row.rstrip().endswith(" go") and "0.00 m off" in row for row in rows.values()), r.out
    assert not any("(relative)" in row for row in rows.values()), r.out
    assert re.search(r"motion capture \(qualisys at 127\.0\.0\.1:\d+\): 6 rigid bodies, \d+ frames", r.out), (
        r.out
    )
