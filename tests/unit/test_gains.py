"""The laws' gains and the 1-D closed loop, pinned to docs/theory.md §2 (continuous time)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.gains import GainSchedule
from fcswarm.config.scenario import loop_clips as default_clips
from fcswarm.protocol.forecast import hold_step
from simworld import scalar

PAPER = dict(T=20.0, alpha=0.05, beta=0.4, h=5.0, k1_max=1e4, k2_max=1e4)


def test_eq23_gain_is_alpha_plus_beta_h_over_time_left():
    g = GainSchedule.of("paper", **PAPER)
    for t in (0.0, 5.0, 19.0):
        k = 0.05 + 0.4 * 5 / (20 - t)
        assert g.gains(t) == pytest.approx((k, k))
    assert g.gains(0.0)[0] == pytest.approx(0.15)


def test_eq20_as_printed_makes_the_gain_negative():
    g = GainSchedule.of("paper-printed", **PAPER)
    assert all(g.gains(t)[0] < 0 for t in np.linspace(0, 19.99, 200))


def test_eq23_residual_at_T_is_0p73_percent():
    xi, zeta = scalar.response(GainSchedule.of("paper", **PAPER), np.array([0.0, 20.0]))
    assert abs(xi[-1]) == pytest.approx(7.28e-3, rel=0.02)
    assert zeta[-1] == pytest.approx(-xi[-1], rel=1e-3)  # on the slow manifold ξ̇ = −ξ (§2.2)


def test_eq23_residual_does_not_depend_on_the_gain_clip():
    ends = [
        scalar.response(
            GainSchedule.of("paper", **{**PAPER, "k1_max": clip, "k2_max": clip}),
            np.array([0, 20.0]),
        )[0][-1]
        for clip in (1e2, 1e4, 1e6)
    ]
    assert np.ptp(ends) < 1e-3 * abs(ends[0])


def test_eq23_transition_matrix_matches_theory():
    phi = scalar.transition(GainSchedule.of("paper", **PAPER), 20.0)
    expected = np.array([[-0.00728, -0.01034], [0.00729, 0.01034]])
    np.testing.assert_allclose(phi, expected, rtol=0.01, atol=2e-5)


def test_eq20_as_printed_diverges():
    xi, _ = scalar.response(GainSchedule.of("paper-printed", **PAPER), np.array([0.0, 15.0]))
    assert abs(xi[-1]) > 100


def test_eq15_benchmark_has_not_converged_at_30s():
    g = GainSchedule.of("benchmark", T=20.0, kp=0.05, kv=0.05)
    xi, _ = scalar.response(g, np.array([0.0, 30.0]))
    assert abs(xi[-1]) == pytest.approx(0.458, rel=0.02)


def test_prescribed_time_law_follows_its_closed_form_and_vanishes_at_T():
    g = GainSchedule.of("prescribed", T=20.0, c1=12.0, c2=6.0, k1_max=1e8, k2_max=1e4)
    t = np.linspace(0, 20, 401)
    xi, _ = scalar.response(g, t)
    s = (20 - t) / 20
    np.testing.assert_allclose(xi, 4 * s**3 - 3 * s**4, atol=1e-6)
    assert abs(xi[-1]) < 1e-6


def test_fixed_time_laws_switch_to_constant_gains_after_T():
    for law in ("paper", "paper-printed", "prescribed"):
        g = GainSchedule.of(law, T=5.0, kp_after=1.0, kv_after=2.0)
        assert g.gains(5.0) == (1.0, 2.0)
        assert g.gains(50.0) == (1.0, 2.0)
    assert GainSchedule.of("benchmark", T=5.0, kp=0.3, kv=0.4).gains(50.0) == (0.3, 0.4)


def test_rearmed_window_restarts_the_law_with_the_constant_gains_as_floor():
    g = GainSchedule.of("prescribed", T=5.0, kp_after=1.0, kv_after=2.0)
    assert g.gains(12.0, t0=10.0) == pytest.approx((12 / 9, 6 / 3))  # law restarted at t0 = 10
    k1, k2 = g.gains(10.0, t0=10.0, rearmed=True)
    assert (k1, k2) == (1.0, 2.0)  # 12/25 and 6/5 lie below the floor
    assert g.gains(14.9, t0=10.0, rearmed=True)[1] == pytest.approx(6 / 0.1)


def test_gains_are_clipped_and_paper_law_keeps_k1_equal_k2():
    g = GainSchedule.of("paper", T=20.0, k1_max=625.0, k2_max=50.0)
    assert g.gains(19.9999) == (50.0, 50.0)
    p = GainSchedule.of("prescribed", T=20.0, k1_max=625.0, k2_max=50.0)
    assert p.gains(19.9999) == (625.0, 50.0)


def _zoh_spectral_radius(k1: float, k2: float, dt: float) -> float:
    """Spectral radius of the zero-order-hold loop x+ = (A − B K) x at frozen gains (k1, k2)."""
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[dt * dt / 2], [dt]])
    return float(max(abs(np.linalg.eigvals(A - B @ np.array([[k1, k2]])))))


@pytest.mark.parametrize("dt", [0.002, 0.01, 0.02])
def test_default_clips_keep_the_sampled_loop_stable(dt):
    """docs/theory.md §2.7: a sampled loop goes unstable near k·dt ≈ 2; the default clips stay well inside."""
    k1_max, k2_max = default_clips(dt)
    assert k2_max * dt == pytest.approx(0.5)
    assert _zoh_spectral_radius(k1_max, k2_max, dt) < 1.0
    assert _zoh_spectral_radius(k1_max, 2.5 / dt, dt) > 1.0  # what an unclipped gain reaches near T


def test_sampled_prescribed_loop_with_default_clips_reaches_T_with_tiny_error():
    dt = 0.01
    g = GainSchedule.of("prescribed", T=20.0, k1_max=default_clips(dt)[0], k2_max=default_clips(dt)[1])
    p, v, a = np.array([1.0]), np.array([0.0]), np.array([0.0])
    for k in range(2000):
        k1, k2 = g.gains(k * dt)
        p, v, a = hold_step(p, v, a, -k1 * p - k2 * v, dt)
    assert abs(float(p[0])) < 1e-6


def test_delay_clip_tightens_the_sampled_loop_clip_by_the_measured_latency():
    from agent.gains import delay_clip

    assert delay_clip(100.0, 20.0, 0.02, 0.0) == (100.0, 20.0)  # no latency: unchanged
    k1, k2 = delay_clip(100.0, 20.0, 0.02, 0.05)
    assert k2 == pytest.approx(0.5 / 0.07) and k1 == pytest.approx(k2**2 / 4)
    assert delay_clip(1.0, 2.0, 0.02, 0.05) == (1.0, 2.0)  # gains already below the cap are kept
