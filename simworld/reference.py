"""The in-process reference runner: the agents' laws, the virtual leader and the bodies in one loop.

It composes the same pieces the processes run (:mod:`agent.protocol`, :mod:`agent.gains`, the planner or
a constant-velocity virtual leader, :mod:`simworld.bodies`, the world and the leaders' range sensors),
in one of two modes chosen by the scenario's ``controller.acceleration_feedback``:

``solve``    the paper's continuous-time closed loop. The neighbours' accelerations v̇_j of eqs. (15)/(23)
             are the commands of the same instant, found by solving the algebraic loop exactly
             (``docs/theory.md`` §3.4). The state is integrated with classical Runge–Kutta steps no
             longer than :meth:`GainSchedule.step_bound`, which shrink with 1/k and with the time left
             in the window, and a step always ends on the window's end, so the integration stays
             accurate as the gains grow.
``delayed``  the sampled loop the agent processes run, with their pipelined timing (docs/theory.md §9):
             at each tick t_k every agent computes u_i from its own state measured at t_k and the
             states its in-neighbours shared for t_k (each one's forecast from its sample of t_k−1 and
             its command then), with their accelerations (one tick old, Remark 2), and the body holds
             u_i until t_k+1 (exact zero-order-hold step); the planner steps on the leaders' reports of
             t_k−1.

Each tick: the leaders' beams are sampled (at the sensor rate) and reported with their formation
errors; the planner advances the virtual leader on those reports (``delayed``: on the tick before's)
and may change the scale s of eq. (39); a jump of s or the end of a change re-arms the fixed-time window,
a change in progress is fed forward (docs/theory.md §2.7); then every agent's command is computed and the
bodies move.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from agent import avoidance
from agent.gains import GainSchedule, ScaleWatch
from agent.protocol import SettlingError, SwarmOperator, limit_command, scaled_offsets
from fcswarm.config.scenario import Scenario
from fcswarm.graph.topology import Topology
from fcswarm.protocol.forecast import hold_step
from fcswarm.protocol.wire import UNKNOWN_ERROR, quantise, quantise_range
from fcswarm.results.trajectory import Trajectory
from planner.planner import Planner
from planner.virtual_leader import ConstantVelocity, LeaderReport
from simworld.bodies import Bodies
from simworld.sensors import MultiRanger
from simworld.world import World

Progress = Callable[[float, str], None]
"""Called with (simulated time [s], a short status line) now and then during a run."""


class ReferenceRunner:
    """One scenario, ready to run. ``run()`` may be called once."""

    def __init__(self, s: Scenario, wire: bool = False) -> None:
        """``wire``: pass every exchanged value through the wire's float32 and centimetre rounding, as a
        distributed run does (:func:`fcswarm.protocol.wire.quantise`), so the two can be compared tick for
        tick."""
        self.scenario = s
        self.q: Callable[[Any], Any] = quantise if wire else _same
        self.q_range: Callable[[float | None], float | None] = quantise_range if wire else _same
        self.topology = Topology.from_scenario(s)
        self.operator = SwarmOperator(self.topology)
        self.schedule = GainSchedule.from_controller(s.controller, s.bodies.dt, s.planner.rearm_T)
        self.virtual: Planner | ConstantVelocity = (
            Planner(s) if s.goal is not None else ConstantVelocity.from_scenario(s.virtual_leader)
        )
        self.world = World.from_obstacles(s.obstacles)
        self.ranger = MultiRanger(s.sensors, self.world, s.bodies.dt) if s.goal is not None else None
        n = self.topology.n
        self.offsets = np.zeros((n + 1, 3))
        for k, a in enumerate(s.agents):
            if a.offset is not None:
                self.offsets[k] = a.offset
        self.leader_names = [a.name for a in s.leaders]
        self.is_leader = np.array(self.topology.is_leader, bool)[:, None]
        self.t0 = 0.0
        self.rearmed = False
        self.watch = ScaleWatch(max(s.planner.shrink_rate, s.planner.restore_rate))
        self.h_hat = scaled_offsets(self.offsets, self.watch.scale)
        self.h_hat_dot: np.ndarray | None = None
        self.avoidance = avoidance.Avoidance.of(s.safety)
        # each leader's wall barriers, fed the readings its agent hears (agent/process.py)
        sensing = self.avoidance is not None and self.ranger is not None
        self.walls = [
            avoidance.Walls(s.sensors.beams) if sensing and a.role == "leader" else None for a in s.agents
        ]

    # -- the laws ----------------------------------------------------------------------------------

    def _follow_scale(self, t: float) -> None:
        """Take s and ṡ from the virtual leader; a jump of s or the end of a change re-arms the leaders'
        fixed-time window (their offsets move; followers have none and keep their window), the ticks of a
        smooth change do not (:class:`agent.gains.ScaleWatch`)."""
        scale = self.q(self.virtual.scale)
        rate = self.q(self.virtual.scale_rate)
        moved = not np.array_equal(scale, self.watch.scale)
        if self.watch.take(t, scale, rate):
            self.t0, self.rearmed = t, True
        if moved:
            self.h_hat = scaled_offsets(self.offsets, scale)
        self.h_hat_dot = scaled_offsets(self.offsets, rate) if np.any(rate) else None

    def _errors(
        self, t: float, p: np.ndarray, v: np.ndarray, shared: tuple[np.ndarray, ...] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """ξ, ζ (N, 3) of eqs. (3)–(6) for agent states p, v at time t; ``shared``: the (p, v) the agents
        hear of each other when it is not their own state (lockstep's forecasts, docs/theory.md §9)."""
        p_v, v_v, _ = (self.q(x) for x in self.virtual.reference.at(t))
        heard = None if shared is None else (np.vstack([shared[0], p_v]), np.vstack([shared[1], v_v]))
        return self.operator.errors(
            np.vstack([p, p_v]), np.vstack([v, v_v]), self.h_hat, self.h_hat_dot, heard
        )

    def _gains(self, t: float) -> tuple[Any, Any]:
        """(k1, k2), per agent when the leaders' window was re-armed and the followers' was not."""
        leaders = self.schedule.gains(t, self.t0, self.rearmed)
        followers = self.schedule.gains(t)
        if leaders == followers:
            return leaders
        return (
            np.where(self.is_leader, leaders[0], followers[0]),
            np.where(self.is_leader, leaders[1], followers[1]),
        )

    def _command(
        self,
        t: float,
        errors: tuple[np.ndarray, np.ndarray],
        p_meas: np.ndarray,
        v_meas: np.ndarray,
        accel: np.ndarray | None,
    ) -> np.ndarray:
        """u (N, 3) of eq. (15)/(23), limited, then through the avoidance filter when it is on (each agent
        hears every other at its measured state). ``accel``: the neighbours' accelerations (N, 3) of the
        previous tick (``delayed``), or ``None`` to solve the algebraic loop (``solve``)."""
        c = self.scenario.controller
        xi, zeta = errors
        k1, k2 = self._gains(t)
        a_v = self.q(self.virtual.reference.at(t)[2])
        if accel is None:
            u = self.operator.commands_solved(xi, zeta, a_v, k1, k2)
        else:
            u = self.operator.commands(xi, zeta, np.vstack([accel, a_v]), k1, k2)
        dt = self.scenario.bodies.dt
        u = limit_command(u, v_meas, dt, c.u_max, c.v_max)
        if self.avoidance is not None:
            u, _ = avoidance.swarm(u, p_meas, v_meas, self.avoidance, dt, c.u_max, c.v_max, self.walls)
        return u

    def _solved_command(self, t: float, p_meas: np.ndarray, v_meas: np.ndarray) -> np.ndarray:
        return self._command(t, self._errors(t, p_meas, v_meas), p_meas, v_meas, None)

    def _sense(self, p: np.ndarray, p_meas: np.ndarray, errors: np.ndarray) -> list[LeaderReport]:
        """A sensor tick: the leaders' beams cast from where they truly are (``p``), seen by their wall
        barriers as their agents hear them (whole centimetres), and what each leader tells the planner:
        its measured position (``p_meas``), the readings, ‖ξ̄_i‖ of the previous tick
        (:class:`agent.protocol.SettlingError`)."""
        assert self.ranger is not None
        idx = self.topology.leader_index
        readings = self.ranger.read(p[idx])
        for i, ranges in zip(idx, readings, strict=True):
            walls = self.walls[i]
            if walls is not None:
                walls.see(p_meas[i], {b: self.q_range(r) for b, r in ranges.items()})
        return [
            LeaderReport(
                name,
                self.q(p_meas[i]),
                {b: None if r is None else float(self.q(self.q_range(r))) for b, r in ranges.items()},
                float(self.q(errors[i])),
            )
            for name, i, ranges in zip(self.leader_names, idx, readings, strict=True)
        ]

    # -- integration ----------------------------------------------------------------------------------

    def _continuous_tick(
        self,
        t: float,
        dt: float,
        state: tuple[np.ndarray, np.ndarray, np.ndarray],
        u_start: np.ndarray,
        noise: tuple[np.ndarray, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integrate the continuous closed loop from t to t + dt with bounded RK4 steps.

        ``u_start`` is the command at t (the first stage of the first step). The state is stacked as
        one (2N, 3) array [p; v], or (3N, 3) [p; v; a] with an acceleration lag.
        """
        lag = self.scenario.bodies.acceleration_lag
        n = self.topology.n
        n_p, n_v = noise

        def rhs(tau: float, x: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
            p, v = x[:n], x[n : 2 * n]
            if u is None:
                u = self._solved_command(tau, p + n_p, v + n_v)
            if lag > 0:
                a = x[2 * n :]
                return np.concatenate([v, a, (u - a) / lag])
            return np.concatenate([v, u])

        x = np.concatenate(state if lag > 0 else state[:2])
        t_end = t + dt
        ends = [self.t0 + self.schedule.window(self.rearmed), self.schedule.window()]
        window_ends = ends if self.schedule.fixed_time else []
        tau = t
        first: np.ndarray | None = u_start
        while tau < t_end - 1e-12:
            h = min(
                t_end - tau,
                self.schedule.step_bound(tau, self.t0, self.rearmed),
                self.schedule.step_bound(tau),
            )
            for end in window_ends:
                if tau < end - 1e-12 < tau + h:
                    h = end - tau
            k1 = rhs(tau, x, first)
            k2 = rhs(tau + h / 2, x + (h / 2) * k1)
            k3 = rhs(tau + h / 2, x + (h / 2) * k2)
            k4 = rhs(tau + h, x + h * k3)
            x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
            tau += h
            first = None
        a = x[2 * n :] if lag > 0 else state[2]
        return x[:n], x[n : 2 * n], a

    # -- the run ----------------------------------------------------------------------------------------

    def run(self, progress: Progress | None = None, record: bool = True) -> Trajectory:
        """Simulate ``run.duration`` seconds. Ctrl-C stops early and returns what was recorded, marked
        ``interrupted``. With ``record=False`` only the last sample is kept (for benchmarks)."""
        s = self.scenario
        b = s.bodies
        n = self.topology.n
        dt = b.dt
        ticks = round(s.run.duration / dt)
        bodies = Bodies.of(s)
        solve = s.controller.acceleration_feedback == "solve"

        samples = ticks + 1 if record else 1
        rec = {name: np.zeros((samples, n, 3)) for name in ("p", "v", "u", "xi", "zeta")}
        rec_t = np.zeros(samples)
        rec_k = {name: np.zeros((samples, 3)) for name in ("p_v", "v_v", "scale")}
        done = 0
        interrupted = False
        every = max(1, ticks // 100)
        errors = np.full(n, UNKNOWN_ERROR)  # what leaders report before their first command
        settling = SettlingError(dt, s.planner.settle_filter)
        sensed: list[LeaderReport] | None = None  # the leaders' reports of the tick before
        try:
            for k in range(ticks + 1):
                t = k * dt
                p, v = bodies.p, bodies.v
                p_meas, v_meas, accel = (self.q(x) for x in bodies.measure())
                if k == 0:  # what the agents share at tick 0: their first samples
                    shared = (p_meas, v_meas, accel)
                due = self.ranger is not None and self.ranger.due(k)
                now = self._sense(p, p_meas, errors) if due else None
                self.virtual.step(t, dt, now if solve else sensed)  # sampled: the reports of tick k − 1
                sensed = now
                self._follow_scale(t)
                measured = self._errors(t, p_meas, v_meas, None if solve else shared)
                u = self.q(self._command(t, measured, p_meas, v_meas, None if solve else shared[2]))
                if not solve:  # what each agent shares for the next tick: its forecast
                    shared = tuple(
                        self.q(x) for x in hold_step(p_meas, v_meas, accel, u, dt, b.acceleration_lag)
                    )
                xi, zeta = measured if bodies.exact else self._errors(t, p, v)
                errors = settling.update(measured[0])
                row = k if record else 0
                p_v, v_v, _ = self.virtual.reference.at(t)
                rec_t[row] = t
                rec["p"][row], rec["v"][row], rec["u"][row] = p, v, u
                rec["xi"][row], rec["zeta"][row] = xi, zeta
                rec_k["p_v"][row], rec_k["v_v"][row], rec_k["scale"][row] = p_v, v_v, self.watch.scale
                done = k + 1
                if k == ticks:
                    break
                if solve:
                    state = (bodies.p, bodies.v, bodies.a)
                    bodies.p, bodies.v, bodies.a = self._continuous_tick(t, dt, state, u, bodies.noise)
                else:
                    bodies.step(u, dt)
                if progress is not None and k % every == 0:
                    worst = float(np.linalg.norm(xi, axis=1).max())
                    progress(t, f"max |xi| {worst:.3g} m, {self.virtual.mode}")
        except KeyboardInterrupt:
            interrupted = True
        keep = done if record else 1
        events = list(getattr(self.virtual, "events", []))
        return Trajectory(
            names=self.topology.names,
            is_leader=self.topology.is_leader,
            t=rec_t[:keep],
            p=rec["p"][:keep],
            v=rec["v"][:keep],
            u=rec["u"][:keep],
            xi=rec["xi"][:keep],
            zeta=rec["zeta"][:keep],
            p_v=rec_k["p_v"][:keep],
            v_v=rec_k["v_v"][:keep],
            scale=rec_k["scale"][:keep],
            events=events,
            interrupted=interrupted,
        )


def simulate(s: Scenario, progress: Progress | None = None) -> Trajectory:
    """Run a scenario in the reference runner and return its trajectory."""
    return ReferenceRunner(s).run(progress)


def _same(x: Any) -> Any:
    return x
