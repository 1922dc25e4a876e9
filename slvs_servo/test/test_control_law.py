"""Control law, gains, limits and the servo session: properties and closed-loop geometry."""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from slvs_phase.features import angle_error, features_from_pose, pose_from_features
from slvs_servo.control import (ControlLaw, InteractionChoice, limit_acceleration,
                                saturate_twist, ServoSession, SessionState, StopCriteria)
from slvs_servo.gains import AdaptiveGain, ConstantGain, make_gain
from slvs_servo.interaction import interaction_matrix, pseudo_inverse

S_STAR = np.array([0.05, 0.0, 0.45, 0.8, 1.0])   # the paper's s*
S_0 = np.array([0.03, 0.0, 0.5, 0.5, -0.2])      # the paper's s0

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
# features in a broad but non-degenerate range (seam depth z_o + w y_s >= 0.05 m)
features = st.tuples(st.floats(-0.3, 0.3), st.floats(-0.1, 0.1), st.floats(0.2, 1.0),
                     st.floats(-2.0, 2.0), st.floats(-1.5, 1.5)).map(np.array)
twists = st.lists(finite, min_size=6, max_size=6).map(np.array)
limits = st.floats(1e-4, 10.0)


def _move(c_T_pipe, twist, dt):
    """The pipe seen after the camera moved at `twist` (camera frame) for dt seconds."""
    from scipy.linalg import expm
    v, w = twist[:3], twist[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    M[:3, 3] = v
    return expm(-dt * M) @ c_T_pipe


def _closed_loop(law, criteria, dt, s0=S_0, s_star=S_STAR):
    c_T_pipe = pose_from_features(s0)
    session = ServoSession(s_star, law, criteria)
    errors = []
    while True:
        s = features_from_pose(c_T_pipe)
        errors.append(s - s_star)
        step = session.update(s)
        if step.done:
            return step, np.array(errors)
        c_T_pipe = _move(c_T_pipe, step.twist, dt)


# -- saturation and acceleration -------------------------------------------------------------

@given(twists, limits, limits)
def test_saturation_is_never_exceeded_and_keeps_the_direction(twist, vmax, wmax):
    out, scale = saturate_twist(twist, vmax, wmax)
    assert np.linalg.norm(out[:3]) <= vmax * (1 + 1e-12)
    assert np.linalg.norm(out[3:]) <= wmax * (1 + 1e-12)
    assert 0.0 <= scale <= 1.0
    np.testing.assert_allclose(out, scale * twist)


@given(twists, twists, st.floats(1e-3, 1.0), limits, limits)
def test_acceleration_limit_bounds_the_change(twist, previous, dt, a_lin, a_ang):
    out, limited = limit_acceleration(twist, previous, dt, a_lin, a_ang)
    d = out - previous
    assert np.linalg.norm(d[:3]) <= a_lin * dt * (1 + 1e-9) + 1e-12 * np.abs(previous).max()
    assert np.linalg.norm(d[3:]) <= a_ang * dt * (1 + 1e-9) + 1e-12 * np.abs(previous).max()
    if not limited:
        np.testing.assert_array_equal(out, twist)


@settings(deadline=None)
@given(features, features, st.floats(0.01, 50.0), limits, limits,
       st.sampled_from(list(InteractionChoice)))
def test_the_law_never_exceeds_the_speed_limits(s, s_star, gain, vmax, wmax, choice):
    law = ControlLaw(choice, ConstantGain(gain), vmax, wmax, 0.5, 2.0)
    previous, _ = saturate_twist(np.array([1.0, -1.0, 0.5, 0.3, 0.2, -0.1]), vmax, wmax)
    for prev, dt in ((None, None), (previous, 0.2)):
        out = law.compute(s, s_star, prev, dt)
        assert np.linalg.norm(out.twist[:3]) <= vmax * (1 + 1e-9)
        assert np.linalg.norm(out.twist[3:]) <= wmax * (1 + 1e-9)


bad_values = st.sampled_from([math.nan, math.inf, -math.inf])


@settings(deadline=None)
@given(features, features, st.integers(0, 4), bad_values, st.booleans())
def test_zero_output_on_invalid_features(s, s_star, index, bad, flag_invalid):
    session = ServoSession(s_star, ControlLaw(gain=ConstantGain(1.0)),
                           StopCriteria(max_lost=1000))
    if flag_invalid:
        step = session.update(s, valid=False, reason='mask too small')
    else:
        s = s.copy()
        s[index] = bad
        step = session.update(s)
    np.testing.assert_array_equal(step.twist, np.zeros(6))
    assert step.state is SessionState.WAITING
    assert session.update(None).twist.tolist() == [0.0] * 6


def test_invalid_features_after_motion_stop_the_motion_then_abort():
    session = ServoSession(S_STAR, ControlLaw(), StopCriteria(max_lost=3))
    assert np.any(session.update(S_0).twist != 0.0)
    for i in range(2):
        step = session.update(S_0, valid=False, reason='axis fit failed')
        assert step.state is SessionState.WAITING and not np.any(step.twist)
    step = session.update(S_0, valid=False, reason='axis fit failed')
    assert step.state is SessionState.ABORTED and 'features lost' in step.reason
    assert 'axis fit failed' in step.reason
    # once done, nothing moves again
    assert not np.any(session.update(S_0).twist)


# -- the law -------------------------------------------------------------------------------

def test_unsaturated_law_is_minus_gain_times_pinv():
    law = ControlLaw(InteractionChoice.CURRENT, ConstantGain(0.7), math.inf, math.inf)
    out = law.compute(S_0, S_STAR)
    expected = -0.7 * pseudo_inverse(interaction_matrix(S_0)) @ (S_0 - S_STAR)
    np.testing.assert_allclose(out.twist, expected, rtol=1e-12)
    assert out.saturation == 1.0
    # first-order decrease: L v = -lambda e
    np.testing.assert_allclose(interaction_matrix(S_0) @ out.twist, -0.7 * (S_0 - S_STAR),
                               atol=1e-12)


def test_interaction_choices_follow_their_formulas():
    L0, Ls = interaction_matrix(S_0), interaction_matrix(S_STAR)
    expected = {InteractionChoice.CURRENT: L0, InteractionChoice.DESIRED: Ls,
                InteractionChoice.MEAN: 0.5 * (L0 + Ls),
                InteractionChoice.MEAN_FEATURES: interaction_matrix(0.5 * (S_0 + S_STAR))}
    for choice, L in expected.items():
        np.testing.assert_allclose(ControlLaw(choice).interaction_for(S_0, S_STAR), L)
    assert InteractionChoice.parse('Mean') is InteractionChoice.MEAN
    with pytest.raises(ValueError, match='one of'):
        InteractionChoice.parse('average')


def test_adaptive_gain_matches_visp_formula():
    g = AdaptiveGain(4.0, 0.4, 30.0)
    assert g(0.0) == pytest.approx(4.0)
    assert g(1e6) == pytest.approx(0.4)
    x = 0.05
    assert g(x) == pytest.approx(3.6 * math.exp(-30.0 * x / 3.6) + 0.4)
    h = 1e-7
    assert (g(h) - g(0.0)) / h == pytest.approx(-30.0, rel=1e-5)
    assert isinstance(make_gain(0.5), ConstantGain)
    assert make_gain(None, 4.0, 0.4, 30.0) == g
    with pytest.raises(ValueError, match='gain at infinity'):
        AdaptiveGain(0.4, 4.0, 30.0)
    with pytest.raises(ValueError, match='positive'):
        ConstantGain(0.0)
    with pytest.raises(ValueError, match='needs at_zero'):
        make_gain(None, 4.0, None, 30.0)


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match='max_linear_speed'):
        ControlLaw(max_linear_speed=0.0)
    with pytest.raises(TypeError, match='callable'):
        ControlLaw(gain=0.5)
    with pytest.raises(ValueError, match='tolerances'):
        StopCriteria(position_tolerance=-1.0)


# -- closed loop on exact geometry -------------------------------------------------------------

@pytest.mark.parametrize('choice', [InteractionChoice.CURRENT, InteractionChoice.DESIRED,
                                    InteractionChoice.MEAN])
def test_paper_configuration_converges_on_exact_features(choice):
    law = ControlLaw(choice, ConstantGain(0.5), math.inf, math.inf)
    step, errors = _closed_loop(law, StopCriteria(max_iterations=300), 0.2)
    assert step.state is SessionState.CONVERGED, step.reason
    assert abs(errors[-1][0]) < 1e-5
    assert angle_error(errors[-1] + S_STAR, S_STAR) < math.radians(0.01)
    # lambda dt = 0.1 per step: the error norm falls by about 0.9 per iteration
    assert 60 <= step.iteration <= 110


def test_welding_speed_limits_hold_in_closed_loop():
    law = ControlLaw(InteractionChoice.MEAN, ConstantGain(0.2))
    c_T_pipe = pose_from_features(S_0)
    session = ServoSession(S_STAR, law)
    for _ in range(30):
        step = session.update(features_from_pose(c_T_pipe))
        assert np.linalg.norm(step.twist[:3]) <= 0.020 + 1e-12
        assert np.linalg.norm(step.twist[3:]) <= math.radians(5.0) + 1e-12
        if step.done:
            break
        c_T_pipe = _move(c_T_pipe, step.twist, 4.0)
    assert step.state is SessionState.CONVERGED


def test_max_iterations_aborts_with_a_reason():
    law = ControlLaw(gain=ConstantGain(0.5))
    step, _ = _closed_loop(law, StopCriteria(max_iterations=5), 0.2)
    assert step.state is SessionState.ABORTED
    assert step.iteration == 5 and 'not converged after 5 iterations' in step.reason
    assert not np.any(step.twist)


def test_divergence_is_detected():
    # a wrong sign (the camera moving away) makes the error grow every iteration
    session = ServoSession(S_STAR, ControlLaw(gain=ConstantGain(0.5), max_linear_speed=1.0,
                                              max_angular_speed=1.0),
                           StopCriteria(divergence_iterations=4, divergence_ratio=1.2))
    c_T_pipe = pose_from_features(S_0)
    for _ in range(50):
        step = session.update(features_from_pose(c_T_pipe))
        if step.done:
            break
        c_T_pipe = _move(c_T_pipe, -step.twist, 0.2)
    assert step.state is SessionState.ABORTED and 'diverging' in step.reason
    assert step.iteration <= 10


def test_degenerate_features_abort_instead_of_moving():
    session = ServoSession(S_STAR)
    step = session.update([0.0, 0.0, 0.45, 30.0, 0.0])
    assert step.state is SessionState.ABORTED and 'degenerate' in step.reason
    assert not np.any(step.twist)


def test_converged_at_once_commands_nothing():
    step = ServoSession(S_STAR).update(S_STAR + [2e-6, -2e-6, 1e-6, 1e-7, 0.0])
    assert step.state is SessionState.CONVERGED and step.iteration == 0
    assert not np.any(step.twist)
