"""Time-varying gains of the outer-loop laws: eq. (15), eq. (23) with eq. (20), and the prescribed-time
variant. Pure functions of time, no I/O.

Every law here reduces, per agent and per axis, to the error dynamics ξ̈ = −k1(t) ξ − k2(t) ξ̇
(eqs. 18, 24; ``docs/theory.md`` §3.4). The laws differ only in (k1, k2):

``benchmark``  Theorem 1, eq. (15): k1 = kp, k2 = kv, for all t.
``paper``      Theorem 2, eq. (23): k1 = k2 = α + β μ̇/μ with the blow-up function μ = (T/(T−t))^h,
               so μ̇/μ = h/(T−t). Eq. (20) prints μ = ((T−t)/T)^h; that sign makes the gain negative
               (docs/theory.md §2.1), so fcswarm reads eq. (20) as its reciprocal. Even so the error at T
               is not zero: 0.73 % of ξ(0) remains with α = 0.05, β = 0.4, h = 5, T = 20 s (§2.2-2.3),
               because the proof step (26) does not hold.
``paper-printed``  eq. (23) with eq. (20) exactly as printed: k = α − βh/(T−t) < 0. Kept only to show
               that it diverges.
``prescribed`` fcswarm's variant (docs/theory.md §2.6): k1 = c1/(T−t)², k2 = c2/(T−t). From rest the error
               is ξ0 [4(s/T)³ − 3(s/T)⁴], s = T−t, for c1 = 12, c2 = 6: zero, with zero velocity and zero
               command, at t = T.

For t ≥ T the fixed-time laws switch to constant gains (kp_after, kv_after) (docs/theory.md §2.7). A
window can be re-armed at a later time t0 (a jump of the formation's scale or the end of a smooth
change, :func:`scale_rearms`; during a change the δ̂̇ feed-forward follows the offsets under the running
window): the law then restarts at t − t0, and while re-armed the gains never fall below the constant
ones. Gains are clipped at (k1_max, k2_max) so a loop sampled every dt stays stable; ``paper`` and
``paper-printed`` keep k1 = k2 and clip their one gain at min(k1_max, k2_max). On the wall clock an
agent also clips by the measured age of its neighbours' samples (:func:`delay_clip`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from fcswarm.config.scenario import Controller, loop_clips

_TINY = 1e-12


def delay_clip(k1: float, k2: float, dt: float, latency: float) -> tuple[float, float]:
    """The clip of :func:`fcswarm.config.scenario.loop_clips` for a loop whose neighbour information is
    also ``latency`` seconds old (measured by the agent: the age of the samples it used): k2·(dt +
    latency) ≤ 0.5 and k1 ≤ k2²/4. With 50 ms of link delay the prescribed law's gains near T otherwise
    destabilise the coupled loop (the fault matrix, docs/runtime.md §4.4)."""
    if latency <= 0:
        return k1, k2
    k1_cap, k2_cap = loop_clips(dt + latency)
    return min(k1, k1_cap), min(k2, k2_cap)


def scale_rearms(old: Any, new: Any, old_rate: Any, new_rate: Any, elapsed: float, max_rate: float) -> bool:
    """Whether taking the scaling vector s of eq. (39) re-arms a leader's fixed-time window
    (docs/theory.md §2.7). ``old``/``new``: the previous and this sample's s, ``elapsed`` [s] apart, with
    their published rates ṡ. It re-arms

    - when s jumps: it moved further than ``max_rate`` [1/s] per axis allows (the planner's shrink and
      restore rates), e.g. a restarted planner's s = 1; a tolerance covers the wire's float32 rounding;
    - when a formation change ends (ṡ falls to zero): the new window brings what is left of the change's
      error to zero within ``rearm_T``.

    During a smooth change the δ̂̇ feed-forward of eqs. (3)-(6) follows the moving offsets and the running
    window's gains stay the law's; restarting the window every tick would hold them at the values a
    fresh window starts with."""
    step = max(abs(a - b) for a, b in zip(_floats(new), _floats(old), strict=True))  # 3 floats: no numpy
    jumped = step > max_rate * max(elapsed, 0.0) * (1.0 + 1e-3) + 1e-6
    ended = any(_floats(old_rate)) and not any(_floats(new_rate))
    return jumped or ended


def _floats(x: Any) -> list[float]:
    return x.tolist() if isinstance(x, np.ndarray) else [float(c) for c in x]


class ScaleWatch:
    """The scaling vector s a leader follows, with the sample it last took, and whether taking the next
    one re-arms the fixed-time window (:func:`scale_rearms`). ``max_rate`` [1/s]: the planner's largest
    shrink or restore rate."""

    def __init__(self, max_rate: float) -> None:
        self.max_rate = max_rate
        self.scale = np.ones(3)
        self.rate = np.zeros(3)
        self.t = 0.0
        self._seen = False

    def take(self, t: float, scale: Any, rate: Any) -> bool:
        """Take the sample (s, ṡ) of time ``t``; returns whether it re-arms the window. A sample no
        newer than the last one taken (the wall clock may deliver one twice) is ignored."""
        if self._seen and t <= self.t:
            return False
        rearm = scale_rearms(self.scale, scale, self.rate, rate, t - self.t, self.max_rate)
        self.scale, self.rate, self.t, self._seen = np.array(scale, float), np.array(rate, float), t, True
        return rearm


@dataclass(frozen=True)
class GainSchedule:
    """(k1, k2) of a scenario's controller as a function of the time since its window opened, with the
    clips resolved. See the module docstring."""

    controller: Controller
    k1_max: float = math.inf
    k2_max: float = math.inf
    rearm_T: float | None = None
    """Length of a re-armed window [s] (default: the controller's T)."""

    @classmethod
    def from_controller(cls, c: Controller, dt: float, rearm_T: float | None = None) -> GainSchedule:
        """The schedule a scenario's controller asks for, with clips defaulting to those of a loop sampled
        every ``dt`` (:func:`fcswarm.config.scenario.loop_clips`)."""
        k1_default, k2_default = loop_clips(dt)
        return cls(
            c,
            k1_max=k1_default if c.k1_max is None else c.k1_max,
            k2_max=k2_default if c.k2_max is None else c.k2_max,
            rearm_T=rearm_T,
        )

    def window(self, rearmed: bool = False) -> float:
        """The length of the fixed-time window [s]: T, or ``rearm_T`` once re-armed."""
        return self.rearm_T if rearmed and self.rearm_T is not None else self.controller.T

    @classmethod
    def of(cls, law: str, k1_max: float = math.inf, k2_max: float = math.inf, **fields: Any) -> GainSchedule:
        """A schedule from controller fields given by name (``GainSchedule.of("paper", T=20)``)."""
        return cls(Controller(law=law, **fields), k1_max, k2_max)  # type: ignore[arg-type]

    @property
    def law(self) -> str:
        return self.controller.law

    @property
    def T(self) -> float:
        return self.controller.T

    @property
    def fixed_time(self) -> bool:
        """Whether the law has a window of length T (every law but ``benchmark``)."""
        return self.law != "benchmark"

    def gains(self, t: float, t0: float = 0.0, rearmed: bool = False) -> tuple[float, float]:
        """(k1, k2) at time ``t`` for a window that opened at ``t0``.

        ``rearmed`` marks a window re-opened after a reference jump; its gains are at least
        (kp_after, kv_after).
        """
        c = self.controller
        if c.law == "benchmark":
            return c.kp, c.kv
        tau = max(t - t0, 0.0)
        T = self.window(rearmed)
        if tau >= T:
            return c.kp_after, c.kv_after
        s = max(T - tau, _TINY)
        if c.law == "paper":
            k = min(c.alpha + c.beta * c.h / s, self.k1_max, self.k2_max)
            k1, k2 = k, k
        elif c.law == "paper-printed":
            k = max(c.alpha - c.beta * c.h / s, -min(self.k1_max, self.k2_max))
            k1, k2 = k, k
        elif c.law == "prescribed":
            k1 = min(c.c1 / s**2, self.k1_max)
            k2 = min(c.c2 / s, self.k2_max)
        else:
            raise ValueError(f"unknown law {c.law!r}")
        if rearmed:
            return max(k1, c.kp_after), max(k2, c.kv_after)
        return k1, k2

    def step_bound(self, t: float, t0: float = 0.0, rearmed: bool = False, accuracy: float = 0.05) -> float:
        """The longest integration step that resolves the closed loop near ``t`` to ``accuracy``:
        a fraction of 1/k2, 1/√k1 and of the time left in the window (the gains' own time scale),
        never below the fraction of 1/k at the clip."""
        k1, k2 = self.gains(t, t0, rearmed)
        rate = max(abs(k2), math.sqrt(abs(k1)), _TINY)
        bound = accuracy / rate
        tau = t - t0
        T = self.window(rearmed)
        if self.fixed_time and 0.0 <= tau < T:
            clip_rate = max(min(self.k2_max, 1e6), math.sqrt(min(self.k1_max, 1e12)))
            bound = min(bound, max(2 * accuracy * (T - tau), accuracy / clip_rate))
        return bound
