"""run.mcap read back with the mcap library: Foxglove's schema names, the obstacles, and every sample's
bodies, virtual leader, mode and errors equal to the trajectory it was written from."""

from __future__ import annotations

import json

import numpy as np
from mcap.reader import make_reader

from fcswarm.config.scenario import load
from fcswarm.results import foxglove
from fcswarm.results.trajectory import Trajectory
from simworld.reference import ReferenceRunner


def test_the_mcap_holds_the_scene_poses_errors_and_planner_of_the_run(tmp_path):
    s = load("experiment1", ["run.duration=4"])
    tr: Trajectory = ReferenceRunner(s).run()
    path = tmp_path / "run.mcap"
    n = foxglove.write(path, s, tr)
    ks = foxglove.samples(tr)
    assert ks[0] == 0 and ks[-1] == len(tr.t) - 1 and np.allclose(np.diff(tr.t[ks[:-1]]), 0.1)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        names = {sc.name for sc in summary.schemas.values()}
        assert {"foxglove.SceneUpdate", "foxglove.PoseInFrame"} <= names
        assert {sc.encoding for sc in summary.schemas.values()} == {"jsonschema"}
        messages = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    assert len(messages) == n
    by_topic: dict[str, list] = {}
    for topic, ns, data in messages:
        by_topic.setdefault(topic, []).append((ns, data))
    ((_, static),) = by_topic["/obstacles"]
    (obstacles,) = static["entities"]
    assert obstacles["id"] == "obstacles" and len(obstacles["cubes"]) == len(s.obstacles)
    o = s.obstacles[0]
    assert obstacles["cubes"][0]["size"]["x"] == o.max[0] - o.min[0]
    scene = by_topic["/scene"]
    assert len(scene) == len(ks)
    for (ns, update), k in zip(scene, ks, strict=True):
        assert ns == round(tr.t[k] * 1e9)
        entities = {e["id"]: e for e in update["entities"]}
        for i, name in enumerate(tr.names):
            p = entities[name]["spheres"][0]["pose"]["position"]
            assert [p["x"], p["y"], p["z"]] == tr.p[k, i].tolist()
        v = entities["V"]["spheres"][0]["pose"]["position"]
        assert [v["x"], v["y"], v["z"]] == tr.p_v[k].tolist()
        assert entities["V"]["texts"][0]["text"] == "seek"
        assert len(entities["formation"]["lines"][0]["points"]) == sum(tr.is_leader)
    for i, name in enumerate(tr.names):
        errors = by_topic[f"/agents/{name}/errors"]
        assert [e["xi"] for _, e in errors] == [float(np.linalg.norm(tr.xi[k, i])) for k in ks]
        assert len(by_topic[f"/agents/{name}/pose"]) == len(ks)
    assert [p["scale"] for _, p in by_topic["/planner"]] == tr.scale[ks].tolist()
