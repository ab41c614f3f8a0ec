"""Link states, the link table, the geofence command and the scenario's safety and link thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from agent.protocol import fence_command
from fcswarm.config.scenario import Links, load
from fcswarm.errors import ScenarioError
from fcswarm.runtime.faults import Fault, Injector
from fcswarm.runtime.health import LinkRow, format_tables, link_state, table, valid_table

LINKS = Links(stale_after=0.25, lost_after=1.0)


@pytest.mark.parametrize(
    ("age", "heartbeat", "alive", "state"),
    [
        (0.0, 0.1, True, "live"),
        (0.25, 0.1, True, "live"),
        (0.3, 0.1, True, "stale"),
        (1.0, 0.1, True, "stale"),
        (1.01, 0.1, True, "lost"),
        (0.0, 0.1, False, "lost"),  # the liveliness token is gone: lost whatever the age
        (None, 0.5, True, "stale"),  # heard of, no sample yet
        (None, None, True, "lost"),
        (None, 2.0, True, "lost"),
    ],
)
def test_link_state_rule(age, heartbeat, alive, state):
    assert link_state(age, heartbeat, alive, LINKS) == state


def test_link_table_record_and_terminal_table():
    rows = [
        LinkRow("L2", 17, 90, 10, 0.02, 49.5, 0.3, True, "live"),
        LinkRow("V", None, 0, 0, None, 0.0, None, False, "lost"),
    ]
    assert rows[0].loss == pytest.approx(0.1) and rows[1].loss == 0.0
    rec = table("L1", 3.0, "degraded", rows, ["separation L2 0.10 m"])
    assert rec["links"][0]["loss"] == pytest.approx(0.1) and rec["links"][1]["state"] == "lost"
    text = format_tables({"L1": rec, "F1": table("F1", 3.0, "hold", [], [])})
    lines = text.splitlines()
    assert lines[0].split()[:4] == ["agent", "mode", "from", "state"]
    l2 = next(line for line in lines if " L2 " in line)
    assert "live" in l2 and "10.0" in l2 and "separation L2" in l2 and "degraded" in l2
    v = next(line for line in lines if " V " in line)
    assert "lost" in v and " - " in v
    assert any("F1" in line and "(no in-neighbours)" in line for line in lines)


def test_partition_cuts_exactly_the_links_across_the_group():
    f = Fault(kind="partition", group=("L1", "F1"), start=1.0, end=2.0)
    assert Injector((f,), "L1").verdict("L2", 1.5) is None  # across: cut
    assert Injector((f,), "L2").verdict("L1", 1.5) is None
    assert Injector((f,), "F1").verdict("L1", 1.5) == 0.0  # inside the group: kept
    assert Injector((f,), "L3").verdict("L2", 1.5) == 0.0  # outside: kept
    assert Injector((f,), "L1").verdict("L2", 2.0) == 0.0  # after the end: restored


def test_fence_command_brakes_back_only_outside():
    low, high = (-1.0, -1.0, 0.0), (1.0, 1.0, 2.0)
    u = np.array([0.3, 0.0, 0.0])
    kept, acted = fence_command(u, np.array([0.5, 0.0, 1.0]), np.zeros(3), low, high, 1.0, 2.0)
    assert not acted and kept is u
    out, acted = fence_command(u, np.array([1.5, 0.0, 2.5]), np.array([0.2, 0.0, 0.0]), low, high, 1.0, 2.0)
    assert acted
    np.testing.assert_allclose(out, [-0.5 - 0.4, 0.0, -0.5])  # back towards (1, 0, 2), velocity damped
    assert fence_command(u, np.array([9.0, 9.0, 9.0]), np.zeros(3), None, None, 1.0, 2.0) == (u, False)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["links.lost_after=0.2"], "links.lost_after: must be longer than links.stale_after"),
        (["links.health_rate=0"], "links.health_rate"),
        (["safety.geofence_min=[0,0,0]"], "give both corners or neither"),
        (
            ["safety.geofence_min=[0,0,0]", "safety.geofence_max=[0,5,5]"],
            "must be below safety.geofence_max on every axis",
        ),
        (
            ["safety.geofence_min=[0,0,0]", "safety.geofence_max=[0.5,0.5,0.5]"],
            "starts outside the geofence",
        ),
        (["safety.min_separation=-1"], "safety.min_separation"),
        (
            ["safety.avoidance=true", "safety.avoid_radius=0.1"],
            "safety.avoid_radius: must be larger than safety.avoid_distance",
        ),
        (
            ["safety.avoidance=true", "safety.avoid_braking=2"],
            r"safety.avoid_braking: must be at most controller.u_max \(1.0",
        ),
        (["safety.avoid_gain=0"], "safety.avoid_gain"),
    ],
)
def test_bad_safety_and_link_settings_name_the_entry(overrides, message):
    with pytest.raises(ScenarioError, match=message):
        load("experiment1", overrides)


def test_only_well_formed_health_tables_are_shown():
    good = table("L1", 3.0, "normal", [LinkRow("L2", 1, 2, 0, 0.0, 50.0, 0.1, True, "live")], [])
    assert valid_table(good)
    broken = [
        None,
        {**good, "t": "soon"},
        {**good, "alarms": [3]},
        {**good, "links": [{**good["links"][0], "age": "old"}]},
        {**good, "links": [{k: v for k, v in good["links"][0].items() if k != "state"}]},
        {k: v for k, v in good.items() if k != "mode"},
    ]
    assert not any(valid_table(b) for b in broken)


def test_a_distributed_run_refuses_the_avoidance_filter_without_a_speed_bound_in_one_line(fcswarm, tmp_path):
    """The relative sensor's range follows from controller.v_max (docs/theory.md §8): launch says so
    before it starts anything; the reference runner, which sees every agent, runs the filter without."""
    r = fcswarm("launch", "paper-sim", "--set", "safety.avoidance=true", "--out", str(tmp_path / "run"))
    assert r.code == 2 and "controller.v_max" in r.err and "Traceback" not in r.err
    assert len(r.err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_the_relative_sensor_reports_exactly_the_agents_within_its_range():
    from fcswarm.graph.proximity import sensing_range, within

    p = np.array([[0.0, 0, 1], [0.9, 0, 1], [2.5, 0, 1], [0.0, 1.2, 1]])
    assert [list(x) for x in within(p, 1.0)] == [[1], [0], [], []]
    assert [list(x) for x in within(p, 1.6)] == [[1, 3], [0, 3], [], [0, 1]]
    s = load("room")  # v_max 0.5, dt 0.01: D + 2 v dt + v²/a = 0.2 + 0.01 + 0.5 = 0.71 < avoid_radius 1.0
    assert sensing_range(s) == 1.0
    fast = load("room", ["controller.v_max=1.0"])  # 0.2 + 0.02 + 2.0
    assert sensing_range(fast) == pytest.approx(2.22)


def test_a_run_on_vehicles_turns_the_filter_on_unless_the_hardware_says_not():
    from fcswarm.launcher.hwlaunch import prepare

    assert not load("experiment1").safety.avoidance  # the paper's figures are flown without it
    assert prepare(load("experiment1"), "cfemu", "wall")[0].safety.avoidance
    off = prepare(load("experiment1", ["hardware.avoidance=false"]), "cfemu", "wall")[0]
    assert not off.safety.avoidance
    assert not prepare(load("experiment1"), "sim", "wall")[0].safety.avoidance
    # no speed bound in the scenario: the agents take the bridge's, from which the sensor's range follows
    unbounded = prepare(load("paper-sim"), "cfemu", "wall")[0]
    assert unbounded.safety.avoidance and unbounded.controller.v_max == unbounded.hardware.max_speed
    with pytest.raises(ScenarioError, match=r"safety\.avoid_braking: must be at most controller\.u_max"):
        prepare(load("experiment1", ["controller.u_max=0.3"]), "cfemu", "wall")


def test_the_avoidance_settings_bind_only_a_scenario_that_turns_the_filter_on():
    assert load("experiment1", ["controller.u_max=0.3"]).controller.u_max == 0.3  # avoid_braking 0.5 unused
