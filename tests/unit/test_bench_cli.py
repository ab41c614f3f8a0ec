"""The benchmark command prints a table (its figures are for docs/results.md, not asserted as speeds)."""

from __future__ import annotations

import re

import pytest


def test_bench_prints_a_row_per_size_and_mode(fcswarm):
    r = fcswarm("bench", "--sizes", "16,32", "--neighbours", "")
    assert r.code == 0, r.err
    rows = [line for line in r.out.splitlines() if re.match(r"\| (16|32) \|", line)]
    assert [row.split("|")[3].strip() for row in rows] == ["solve", "delayed", "solve", "delayed"]
    assert all(float(row.split("|")[4].replace(",", "")) > 0 for row in rows)
    assert r.out.startswith("machine: ")


def test_bench_rejects_bad_sizes(fcswarm):
    r = fcswarm("bench", "--sizes", "16,x")
    assert r.code == 2 and "comma-separated whole numbers" in r.err


def test_the_zenoh_floor_is_a_measured_round_trip_between_two_processes():
    """What a loaded 2-core machine still guarantees: every sample came back, well within a tick."""
    from simworld.bench import zenoh_floor

    floor = zenoh_floor(samples=200)
    assert 0.0 < floor["p50"] <= floor["p99"] < 20.0  # [ms]; a 50 Hz tick is 20 ms
    assert 0.0 < floor["cpu_ms"] < 20.0  # the CPU of a round trip was measured


def test_the_codec_bench_times_both_paths_for_every_row():
    from simworld.bench import codec_table

    rows = [line for line in codec_table(frames_per_row=200) if line.startswith("| ") and "---" not in line]
    assert len(rows) == 1 + 6  # the header, then 3 messages x unsigned/signed
    for row in rows[1:]:
        figures = [float(x) for x in row.strip("|").split("|")[2:]]
        assert len(figures) == 4 and all(0.0 < f < 10_000.0 for f in figures)


def test_the_start_up_line_times_and_weighs_each_role_against_the_bare_interpreter():
    from simworld.bench import ROLES, startup, startup_line

    bare_s, bare_mb = startup(None, repeat=1)
    agent_s, agent_mb = startup("agent.process", repeat=1)
    assert 0.0 < bare_s < agent_s and 0.0 < bare_mb < agent_mb  # numpy and Zenoh weigh something
    line = startup_line(repeat=1)
    assert all(f"{m} " in line for m in ROLES) and "the bare interpreter" in line


@pytest.mark.slow
def test_each_process_reports_its_cpu_by_thread_and_its_samples_for_the_per_role_table(tmp_path):
    """A short lockstep launch: every process's audit in links.json says where its CPU went and how many
    samples, waits and wake-ups it had; the bench's per-role rows are made from them."""
    import json

    from fcswarm.config.scenario import load
    from fcswarm.launcher.launch import LaunchOptions, launch
    from simworld.bench import role_rows

    s = load("experiment1", ["run.duration=2"])
    _, folder = launch(s, str(tmp_path / "run"), LaunchOptions(plots=False))
    links = json.loads((folder / "links.json").read_text())["processes"]
    ticks = round(2 / s.bodies.dt) + 1
    for name in ("world", "planner", "agent-L1", "agent-F1"):
        audit = links[name]
        # Zenoh's receive threads are there, if cheap (lockstep's main loop drains their channels)
        assert audit["cpu"]["main"] > 0 and "rx" in audit["cpu"], (name, audit["cpu"])
        # at least one of each a tick (the planner does not wait at tick 0: it steps on the tick before's)
        assert audit["samples"] >= ticks and audit["waits"] >= ticks - 1, name
    rows = role_rows(s, "experiment1 | signed", links)
    assert [r.split(" | ")[2] for r in rows] == ["world", "planner", "leader", "follower"]
    assert rows[2].split(" | ")[3] == "4"  # four leaders


@pytest.mark.parametrize("protocol", ["pipelined", "chained"])
@pytest.mark.parametrize("scenario", ["experiment1", "paper-sim"])
def test_every_wait_of_the_transport_model_has_its_samples_published(scenario, protocol):
    """The model's steps are a protocol that can complete: each key a model process waits for is
    published by another, as many times per tick (on the ticks it is waited for) as it is awaited."""
    from collections import Counter

    from fcswarm.config.scenario import load
    from simworld.bench import model_steps

    s = load(scenario)
    steps = model_steps(s, "m", protocol)
    for every in (1, 10):  # an ordinary tick, a sensor tick
        published = Counter(
            key
            for process in steps.values()
            for step in process
            if every % step.get("every", 1) == 0
            for key in step.get("put", [])
        )
        for name, process in steps.items():
            for step in process:
                if every % step.get("every", 1) == 0:
                    for key, n in step.get("wait", {}).items():
                        assert published[key] >= n, (name, key)
    assert len(steps) == len(s.agents) + 2  # the world, the planner and every agent


@pytest.mark.slow
def test_the_transport_model_of_experiment1_runs_its_ticks(tmp_path):
    from fcswarm.config.scenario import load
    from simworld.bench import transport_model

    for protocol in ("pipelined", "chained"):  # fcswarm's protocol, and the one it replaced
        result = transport_model(load("experiment1"), str(tmp_path / protocol), ticks=200, protocol=protocol)
        assert 0 < result["tick"] < 0.1 and result["cpu"] > 0
