"""The leaders' multi-ranger decks: time-of-flight beams along the body axes (yaw fixed at 0).

A beam reports the distance to the nearest box face it meets within range, with Gaussian noise, or
nothing (``None``) beyond range, as cflib's multi-ranger helper does. Followers carry no sensor, so this
model is only ever given leaders.
"""

from __future__ import annotations

import numpy as np

from fcswarm.config.scenario import BEAM_DIRECTIONS, Sensors
from simworld.world import World


class MultiRanger:
    """Range beams for a set of leaders, sampled every ``every`` control ticks."""

    def __init__(self, cfg: Sensors, world: World, dt: float) -> None:
        self.cfg = cfg
        self.world = world
        self.every = max(1, round(1.0 / (cfg.rate * dt)))
        self.beams = tuple(cfg.beams)
        self.directions = np.array([BEAM_DIRECTIONS[b] for b in self.beams], float).reshape(-1, 3)
        self.rng = np.random.default_rng(cfg.seed)

    def due(self, tick: int) -> bool:
        """Whether a new sample is taken at control tick ``tick``."""
        return tick % self.every == 0

    def read(self, positions: np.ndarray) -> list[dict[str, float | None]]:
        """Readings of every beam of every leader at ``positions`` (L, 3): one dict per leader."""
        L, B = len(positions), len(self.beams)
        origins = np.repeat(np.asarray(positions, float), B, axis=0)
        dirs = np.tile(self.directions, (L, 1))
        ranges = self.world.cast(origins, dirs, self.cfg.range).reshape(L, B)
        if self.cfg.noise > 0:
            finite = np.isfinite(ranges)
            ranges[finite] = np.maximum(
                0.0, ranges[finite] + self.rng.normal(0, self.cfg.noise, finite.sum())
            )
            ranges[ranges > self.cfg.range] = np.inf
        return [
            {
                beam: (None if not np.isfinite(r) else float(r))
                for beam, r in zip(self.beams, row, strict=True)
            }
            for row in ranges
        ]
