"""``fcswarm sweep`` (simworld/sweep.py): every (grid point, seed) is flown, tabulated per run and per
point, plotted, and only the failed runs keep a run folder that repeats them."""

from __future__ import annotations

import csv

from fcswarm.config.scenario import load

BASE = ["--set", "run.duration=3", "--set", "controller.T=2"]


def test_a_sweep_tabulates_every_run_and_keeps_the_failures_only(fcswarm, tmp_path):
    out = tmp_path / "sweep"
    grid = ["--grid", "controller.law=prescribed,paper-printed"]  # paper-printed diverges: fails
    r = fcswarm(
        "sweep",
        "paper-sim",
        *BASE,
        *grid,
        "--seeds",
        "2",
        "--first-seed",
        "3",
        "--jobs",
        "2",
        "--out",
        str(out),
    )
    assert r.code == 1, r.err  # not every run succeeded
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert [(row["point"], row["seed"]) for row in rows] == [
        ("controller.law=prescribed", "3"),
        ("controller.law=prescribed", "4"),
        ("controller.law=paper-printed", "3"),
        ("controller.law=paper-printed", "4"),
    ]
    assert all(row["success"] == "False" for row in rows[2:])  # paper-printed diverges
    v = load("paper-sim").virtual_leader.velocity  # V flies at constant velocity for 3 s
    speed = sum(c * c for c in v) ** 0.5
    assert all(abs(float(row["path_length"]) - 3.0 * speed) < 1e-6 for row in rows)
    summary = (out / "summary.md").read_text()
    for point in ("controller.law=prescribed", "controller.law=paper-printed"):
        won = sum(row["success"] == "True" for row in rows if row["point"] == point)
        assert f"| {point} | 2 | {50 * won:.0f} % ({won}/2) |" in summary
    assert summary in r.out and (out / "sweep.png").stat().st_size > 10_000
    failed = sorted(p.name for p in (out / "failures").iterdir())
    lost = [row for row in rows if row["success"] == "False"]
    assert failed == sorted(f"{row['point'].replace('=', '_')}-seed{row['seed']}" for row in lost)
    assert "controller.law_paper-printed-seed4" in failed
    again = load(
        str(out / "failures" / "controller.law_paper-printed-seed4" / "scenario.toml")
    )  # the folder repeats the run
    assert again.controller.law == "paper-printed" and again.positioning.seed == 4 and again.start.seed == 4


def test_bad_sweep_input_is_one_line(fcswarm, tmp_path):
    for args, expected in (
        (["--grid", "controller.law"], "--grid 'controller.law': expected KEY=V1,V2"),
        (["--grid", "controller.law=prescribed,warp"], "controller.law: expected one of"),
        (["--seeds", "0"], "--seeds: at least 1"),
    ):
        r = fcswarm("sweep", "paper-sim", *BASE, *args, "--out", str(tmp_path / "x"))
        lines = r.err.strip().splitlines()
        assert r.code != 0 and len(lines) == 1 and expected in lines[0], r.err
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


def test_a_sweep_over_several_scenarios_makes_the_scenario_its_first_axis(fcswarm, tmp_path):
    out = tmp_path / "sweep"
    r = fcswarm(
        "sweep", "paper-sim", "experiment1", *BASE, "--grid", "controller.law=prescribed,paper",
        "--seeds", "1", "--jobs", "2", "--out", str(out),
    )  # fmt: skip
    assert r.code in (0, 1), r.err
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert [row["point"] for row in rows] == [
        "paper-sim, controller.law=prescribed",
        "paper-sim, controller.law=paper",
        "experiment1, controller.law=prescribed",
        "experiment1, controller.law=paper",
    ]
    lengths = {row["point"].split(",")[0]: float(row["path_length"]) for row in rows}
    assert lengths["paper-sim"] != lengths["experiment1"]  # each point flew its own scenario
    summary = (out / "summary.md").read_text()
    assert "| experiment1, controller.law=paper | 1 |" in summary and (out / "sweep.png").exists()
    for name in ("paper-sim", "experiment1"):  # and each scenario's points in a plot of their own
        assert (out / f"sweep-{name}.png").stat().st_size > 10_000
    bad = fcswarm("sweep", "paper-sim", "no-such-scenario", *BASE, "--out", str(tmp_path / "bad"))
    lines = bad.err.strip().splitlines()
    assert bad.code == 2 and len(lines) == 1 and "no-such-scenario" in lines[0], bad.err


def test_each_scenario_gets_a_plot_of_its_own_points_under_a_name_of_its_own(tmp_path, monkeypatch):
    from simworld import sweep

    drawn: dict[str, list[tuple[str, int]]] = {}
    monkeypatch.setattr(
        sweep,
        "plot",
        lambda path, summary, keys, radius: drawn.update(
            {path.name: [(r["point"], r["runs"]) for r in summary]}
        ),
    )
    refs = ["experiment1", "a/x.toml", "b/x.toml"]
    points = sweep.parse_grid(["controller.law=paper,prescribed"], refs)
    rows = [
        {"point": p.label, "seed": k, "success": True, "agent_agent_contacts": 0, "min_obstacle_clearance": 0.1,
         "min_agent_separation": 0.2, "time_to_goal": 40.0 + k, "path_length": 7.0}
        for n, p in enumerate(points) for k in range(n + 1)  # a point's run count tells which rows it got
    ]  # fmt: skip
    sweep.write(tmp_path, points, rows, 0.05)
    laws = ["controller.law=paper", "controller.law=prescribed"]
    assert drawn["sweep.png"] == [(p.label, n + 1) for n, p in enumerate(points)]
    assert drawn["sweep-experiment1.png"] == [(laws[0], 1), (laws[1], 2)]
    assert drawn["sweep-x.png"] == [(laws[0], 3), (laws[1], 4)]
    assert drawn["sweep-x-3.png"] == [(laws[0], 5), (laws[1], 6)]  # b/x.toml: the stem was taken
    assert len(drawn) == 4
