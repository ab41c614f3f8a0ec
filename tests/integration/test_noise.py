"""Measurement noise in a distributed run: the world process holds its bodies in the reference runner's
body model (:class:`simworld.bodies.Bodies`), so with the same seed it draws the same noise, and the
distributed run stays the reference runner's tick for tick."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fcswarm.config.scenario import load
from fcswarm.launcher.launch import launch
from fcswarm.results.trajectory import Trajectory
from simworld.bodies import Bodies
from simworld.reference import ReferenceRunner


def test_the_body_model_draws_its_noise_with_the_stated_statistics_and_repeats_with_its_seed():
    p = np.zeros((4, 3))
    one = Bodies(p, p, p, position_noise=0.03, velocity_noise=0.01, seed=7)
    draws = [one.measure() for _ in range(3000)]
    position = np.array([d[0] for d in draws])
    velocity = np.array([d[1] for d in draws])
    assert np.std(position) == pytest.approx(0.03, rel=0.03) and abs(np.mean(position)) < 1e-3
    assert np.std(velocity) == pytest.approx(0.01, rel=0.03)
    again = Bodies(p, p, p, position_noise=0.03, velocity_noise=0.01, seed=7)
    assert np.array_equal(again.measure()[0], draws[0][0])
    assert not np.array_equal(Bodies(p, p, p, position_noise=0.03, seed=8).measure()[0], draws[0][0])
    quiet = Bodies(p, p, p)
    assert np.array_equal(quiet.measure()[0], p) and not quiet.noisy


@pytest.mark.slow
def test_a_noisy_distributed_run_equals_the_reference_tick_for_tick(tmp_path):
    s = load(
        "paper-sim",
        [
            "run.duration=4",
            "bodies.position_noise=0.01",
            "bodies.velocity_noise=0.01",
            "bodies.seed=3",
        ],
    )
    _, folder = launch(s, str(tmp_path / "run"))
    resolved = load(str(folder / "scenario.toml"))
    distributed = Trajectory.load(folder / "trajectory.npz")
    reference = ReferenceRunner(resolved, wire=True).run()
    quiet = dataclasses.replace(resolved.bodies, position_noise=0.0, velocity_noise=0.0)
    noiseless = ReferenceRunner(resolved.replace(bodies=quiet), wire=True).run()
    assert distributed.p.shape == reference.p.shape
    gap = float(np.abs(distributed.p - reference.p).max())
    print(f"paper-sim with noise: distributed vs reference {gap:.3g} m")
    assert gap <= 1e-9
    # every applied command (the last tick's are only recorded, and may not have arrived)
    assert float(np.abs(distributed.u[:-1] - reference.u[:-1]).max()) <= 1e-9
    assert float(np.abs(distributed.u - noiseless.u).max()) > 1e-3  # the noise really acted
