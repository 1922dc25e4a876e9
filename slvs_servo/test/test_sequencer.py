"""The servo sequencer without processes: a fake clock, an exact plant, events in, actions out.

The plant integrates the commanded twist exactly (exp of the twist), so convergence, step
timing and every safety rule are checked on the sequencer alone. Time is int nanoseconds.
"""

import math
import pickle
import tracemalloc

import numpy as np
import pytest
from slvs_phase.features import features_from_pose, pose_from_features
from slvs_servo.sequencer import (Command, FeatureSet, Feedback, Finish, Log, NS, ns_to_stamp,
                                  RequestCapture, Sequencer, ServoParams, ServoState,
                                  stamp_to_ns, Status, Stop, UNKNOWN_ERROR, WorkingVolume)
from slvs_sim.motion import se3_exp

S_STAR = np.array([0.05, 0.0, 0.45, 0.8, 1.0])
S_0 = np.array([0.03, 0.0, 0.5, 0.5, -0.2])
T0 = 1_000 * NS
TICK = NS // 50                   # republish_rate 50 Hz
FAST = {'gain': 2.0, 'step_time': 0.25, 'settle_time': 0.15, 'max_linear_speed': 0.5,
        'max_angular_speed': 2.0, 'max_linear_acceleration': 0.0,
        'max_angular_acceleration': 0.0, 'position_tolerance': 2e-4,
        'angle_tolerance': math.radians(0.05)}


def _move(c_T_pipe, twist, dt):
    """The pipe seen after the camera moved at `twist` (camera frame) for dt seconds."""
    return se3_exp(-dt * np.asarray(twist)) @ c_T_pipe


def _fs(s, stamp, valid=True, reason='', source=None):
    return FeatureSet(np.asarray(s, dtype=np.float64), stamp, valid, reason, stamp, stamp,
                      '', source)


class Rig:
    """Fake clock + exact plant + trigger driver around one Sequencer.

    `run` advances time tick by tick (and to the sequencer's exact deadlines, as the node's
    wake timer does), integrates the plant at the commanded twist, answers captures after
    `capture_latency` with features stamped at the capture, or (continuous) streams
    features every `period`.
    """

    def __init__(self, s0=S_0, sign=1.0, capture_latency=0.05, feature_delay=0.0,
                 answer_captures=True, stream_period=None, **params):
        self.seq = Sequencer(ServoParams(**params))
        self.now = T0
        self.c_T_pipe = pose_from_features(s0)
        self.sign = sign
        self.twist = np.zeros(6)
        self.actions = []
        self.commands = []       # (t, twist) of every Command and Stop
        self.captures = []       # pending (due time, capture id)
        self.capture_count = 0
        self.capture_latency = round(capture_latency * NS)
        self.feature_delay = round(feature_delay * NS)
        self.answer_captures = answer_captures
        self.stream_period = None if stream_period is None else round(stream_period * NS)
        self.next_stream = self.now
        self.valid = True
        self.mutate = None       # callable(FeatureSet) -> FeatureSet for the next sets
        self.finish = None
        self.delayed = []        # (arrival, FeatureSet)
        self.t_pose = self.now   # the plant pose is integrated up to here

    # -- plumbing ------------------------------------------------------------------------

    def do(self, actions):
        for a in actions:
            self.actions.append((self.now, a))
            if isinstance(a, Command):
                assert np.any(a.twist)
                self.sync()
                self.twist = a.twist.copy()
                self.commands.append((self.now, self.twist))
            elif isinstance(a, Stop):
                self.sync()
                self.twist = np.zeros(6)
                self.commands.append((self.now, self.twist))
            elif isinstance(a, RequestCapture):
                self.capture_count += 1
                if self.answer_captures:
                    self.captures.append((self.now + self.capture_latency, a.capture_id))
            elif isinstance(a, Finish):
                assert self.finish is None, 'two Finish actions'
                self.finish = a
        return actions

    def features(self):
        self.sync()
        s = features_from_pose(self.c_T_pipe)
        fs = _fs(s, self.now, self.valid, '' if self.valid else 'axis fit failed', s.copy())
        return self.mutate(fs) if self.mutate is not None else fs

    def sync(self):
        """Integrate the plant up to now (the twist is constant since t_pose)."""
        dt = (self.now - self.t_pose) / NS
        if dt > 0 and np.any(self.twist):
            self.c_T_pipe = _move(self.c_T_pipe, self.sign * self.twist, dt)
        self.t_pose = self.now

    def advance_to(self, t):
        self.now = max(t, self.now)

    def start(self, s_star=S_STAR, **kw):
        self.finish = None
        return self.do(self.seq.start(self.now, s_star, **kw))

    def run(self, limit=120.0, until=None):
        """Advance until Finish (or `until()`), at most `limit` s of fake time."""
        end = self.now + round(limit * NS)
        while self.now < end:
            if self.finish is not None or (until is not None and until()):
                return
            candidates = [self.now + TICK]
            d = self.seq.next_deadline()
            if d is not None and d > self.now:
                candidates.append(d)
            candidates += [t for t, _ in self.captures] + [t for t, _ in self.delayed]
            if self.stream_period is not None:
                candidates.append(self.next_stream)
            t = max(min(candidates), self.now)
            self.advance_to(t)
            for item in [c for c in self.captures if c[0] <= self.now]:
                self.captures.remove(item)
                fs = self.features()
                self.do(self.seq.on_capture_done(self.now, item[1], True, ''))
                self.deliver(fs)
            for item in [c for c in self.delayed if c[0] <= self.now]:
                self.delayed.remove(item)
                self.do(self.seq.on_features(self.now, item[1]))
            if self.stream_period is not None and self.now >= self.next_stream:
                self.next_stream = self.now + self.stream_period
                self.deliver(self.features())
            self.do(self.seq.tick(self.now))
        raise AssertionError(f'no Finish within {limit} s of fake time')

    def deliver(self, fs):
        if self.feature_delay:
            self.delayed.append((self.now + self.feature_delay, fs))
        else:
            self.do(self.seq.on_features(self.now, fs))

    def close(self):
        return self.do(self.seq.close(self.now))

    def of(self, kind):
        return [a for _, a in self.actions if isinstance(a, kind)]

    def nonzero_commands(self):
        return [tw for _, tw in self.commands if np.any(tw)]


def _moves(rig):
    """Durations (s) of the non-zero stretches of the command sequence."""
    out, start = [], None
    for t, tw in rig.commands:
        if np.any(tw) and start is None:
            start = t
        elif not np.any(tw) and start is not None:
            out.append((t - start) / NS)
            start = None
    return out


# -- time ------------------------------------------------------------------------------------

def test_stamps_convert_and_invalid_ones_are_refused():
    assert stamp_to_ns(12, 345) == 12 * NS + 345
    assert ns_to_stamp(12 * NS + 345) == (12, 345)
    with pytest.raises(ValueError, match='negative'):
        stamp_to_ns(-1, 0)
    with pytest.raises(ValueError, match='nanosec'):
        stamp_to_ns(5, 4294967295)
    fs = FeatureSet.from_parts(S_0, (-1, 0))
    assert fs.stamp is None and 'negative' in fs.stamp_problem
    fs = FeatureSet.from_parts(S_0, (3, 999_999_999), axis_stamp=(0, NS))
    assert fs.stamp == 3 * NS + 999_999_999 and fs.axis_stamp is None


# -- step mode -------------------------------------------------------------------------------

def test_step_mode_converges_with_exact_step_timing():
    rig = Rig(**FAST)
    first = rig.start()
    assert [type(a) for a in first] == [Log, Status, Status, RequestCapture]
    assert first[1].message == 'goal accepted' and first[2].message == 'capturing'
    # the first status of a goal carries a defined error, not NaN
    assert first[1].position_error == UNKNOWN_ERROR == first[1].angle_error
    rig.run()
    f = rig.finish
    assert f.outcome == 'succeeded' and f.converged, f.message
    assert 2 <= f.iterations <= 30
    assert rig.capture_count == f.iterations + 1
    assert len(rig.of(Feedback)) == f.iterations
    np.testing.assert_allclose(f.final_error, f.final_source - S_STAR, atol=1e-12)
    rig.sync()
    s = features_from_pose(rig.c_T_pipe)
    assert np.max(np.abs(s[:3] - S_STAR[:3])) < 2e-4
    # every move lasts exactly step_time (the node's wake timer hits the deadline)
    moves = _moves(rig)
    assert len(moves) == f.iterations
    np.testing.assert_allclose(moves, 0.25, atol=1e-9)
    for tw in rig.nonzero_commands():
        assert np.linalg.norm(tw[:3]) <= 0.5 + 1e-12 and np.linalg.norm(tw[3:]) <= 2.0 + 1e-12
    # republished on every tick while moving, and a zero last
    assert len(rig.nonzero_commands()) > 3 * f.iterations
    assert not np.any(rig.commands[-1][1])
    states = [a.state for a in rig.of(Status)]
    assert {ServoState.MOVING, ServoState.SETTLING, ServoState.WAITING_FEATURES} <= set(states)
    assert states[-1] is ServoState.CONVERGED
    idle = rig.close()
    assert idle[0].state is ServoState.IDLE and 'converged' in idle[0].message
    assert not rig.seq.busy


def test_step_mode_ignores_features_stamped_before_the_stop():
    rig = Rig(max_lost_features=2, capture_timeout=0.5, **FAST)
    rig.mutate = lambda fs: _fs(fs.s, fs.stamp - 30 * NS)
    rig.start()
    rig.run()
    assert rig.finish.outcome == 'aborted'
    assert 'features lost' in rig.finish.message
    assert 'no features within capture_timeout' in rig.finish.message
    assert rig.finish.iterations == 0 and not rig.nonzero_commands()


def test_capture_timeout_and_capture_failure_count_as_lost():
    rig = Rig(answer_captures=False, max_lost_features=3, capture_timeout=0.5, **FAST)
    rig.start()
    rig.run()
    assert rig.capture_count == 3
    assert 'features lost (3 invalid feature sets' in rig.finish.message
    assert 'capture_timeout 0.5 s' in rig.finish.message
    # aborted at the third deadline, within one tick
    t_finish = [t for t, a in rig.actions if isinstance(a, Finish)][0]
    assert abs((t_finish - T0) / NS - 1.5) <= TICK / NS + 1e-9
    rig = Rig(answer_captures=False, max_lost_features=1, **FAST)
    rig.start()
    cid = rig.of(RequestCapture)[-1].capture_id
    assert rig.do(rig.seq.on_capture_done(rig.now, cid + 1, False, 'x')) == []  # not ours
    rig.do(rig.seq.on_capture_done(rig.now, cid, False, 'camera unplugged'))
    assert 'capture failed: camera unplugged' in rig.finish.message


def test_step_mode_stale_features_never_move():
    # stamped at the capture, delivered 0.3 s later with feature_max_age 0.1 s
    rig = Rig(feature_delay=0.3, max_lost_features=3, feature_max_age=0.1, **FAST)
    rig.start()
    rig.run()
    assert 'features lost' in rig.finish.message and 'stale features' in rig.finish.message
    assert rig.capture_count == 3 and rig.finish.iterations == 0
    assert not rig.nonzero_commands()


def test_step_mode_invalid_features_never_move():
    rig = Rig(max_lost_features=3, **FAST)
    rig.valid = False
    rig.start()
    rig.run()
    assert 'axis fit failed' in rig.finish.message and rig.capture_count == 3
    assert not rig.nonzero_commands()


# -- continuous mode -------------------------------------------------------------------------

def test_continuous_mode_converges():
    params = dict(FAST, mode='continuous', gain=1.0, max_iterations=100000)
    rig = Rig(stream_period=0.05, **params)
    rig.start()
    assert not rig.of(RequestCapture)
    rig.run()
    assert rig.finish.outcome == 'succeeded', rig.finish.message
    # one iteration per feature set: lambda dt = 0.05 per set
    assert 50 <= rig.finish.iterations <= 400
    assert not np.any(rig.commands[-1][1])


def test_continuous_mode_stops_when_features_go_stale_then_aborts():
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000,
                  feature_max_age=0.5, max_lost_features=2)
    rig = Rig(stream_period=0.05, **params)
    rig.start()
    rig.run(until=lambda: len(rig.nonzero_commands()) > 5)
    rig.stream_period = None                 # the extractor dies
    t_last = rig.now
    rig.run()
    assert rig.finish.outcome == 'aborted' and 'features lost' in rig.finish.message
    stops = [t for t, tw in rig.commands if not np.any(tw) and t > t_last]
    assert stops and (stops[0] - t_last) / NS <= 0.5 + 0.05 + TICK / NS
    assert all(not np.any(tw) for t, tw in rig.commands if t >= stops[0])


def test_cancel_stops_at_once_and_nothing_moves_after():
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000)
    rig = Rig(stream_period=0.05, **params)
    rig.start()
    rig.run(until=lambda: len(rig.nonzero_commands()) > 3)
    out = rig.do(rig.seq.cancel(rig.now))
    assert isinstance(out[0], Stop)
    assert [a.state for a in out if isinstance(a, Status)] == [ServoState.CANCELED]
    assert rig.finish.outcome == 'canceled'
    assert rig.seq.cancel(rig.now) == []       # a second cancel does nothing
    n = len(rig.commands)
    for _ in range(50):                        # features keep coming: nothing moves
        rig.advance_to(rig.now + TICK)
        rig.do(rig.seq.on_features(rig.now, rig.features()))
        rig.do(rig.seq.tick(rig.now))
    assert all(not np.any(tw) for _, tw in rig.commands[n:])
    rig.close()
    assert rig.seq.state is ServoState.IDLE


# -- invalid features and goals --------------------------------------------------------------

@pytest.mark.parametrize('mode', ['step', 'continuous'])
@pytest.mark.parametrize('bad', ['nan', 'inf', 'outside', 'flagged'])
def test_invalid_features_never_move(mode, bad):
    def mutate(fs):
        s = fs.s.copy()
        if bad == 'nan':
            s[2] = math.nan
        elif bad == 'inf':
            s[0] = math.inf
        elif bad == 'outside':
            s[0] = 1e30
        return _fs(s, fs.stamp, valid=bad != 'flagged', reason='mask too small')
    rig = Rig(stream_period=0.05 if mode == 'continuous' else None, mode=mode,
              max_lost_features=3, **FAST)
    rig.mutate = mutate
    rig.start()
    rig.run()
    assert rig.finish.outcome == 'aborted' and 'features lost' in rig.finish.message
    expected = {'nan': 'finite', 'inf': 'finite', 'outside': 'working volume',
                'flagged': 'mask too small'}[bad]
    assert expected in rig.finish.message
    assert not rig.nonzero_commands() and rig.finish.iterations == 0


def test_degenerate_features_abort_without_moving():
    rig = Rig(**FAST)
    rig.mutate = lambda fs: _fs([0.0, 0.0, 0.45, 30.0, 0.0], fs.stamp)
    rig.start()
    rig.run()
    assert rig.finish.outcome == 'aborted' and 'degenerate' in rig.finish.message
    assert not rig.nonzero_commands()


@pytest.mark.parametrize('kw, text', [
    ({'position_tolerance': math.nan}, 'position_tolerance'),
    ({'position_tolerance': -1e-3}, 'position_tolerance'),
    ({'angle_tolerance': math.inf}, 'angle_tolerance'),
    ({'angle_tolerance': 3.0}, 'angle_tolerance'),
    ({'max_iterations': 4294967295}, 'max_iterations'),
    ({'s_star': [1e30, 0.0, 0.45, 0.8, 1.0]}, 'working volume'),
    ({'s_star': [0.05, 0.0, 5.0, 0.8, 1.0]}, 'working volume'),
    ({'s_star': [0.05, math.nan, 0.45, 0.8, 1.0]}, 'finite'),
    ({'s_star': [0.0, 0.0, 0.45, 50.0, 0.0]}, 'camera y axis'),
    ({'use_taught': True}, 'no taught features'),
])
def test_bad_goals_are_refused_with_a_reason(kw, text):
    rig = Rig(**FAST)
    kw = dict(kw)
    s_star = kw.pop('s_star', S_STAR)
    out = rig.start(s_star, **kw)
    assert isinstance(out[-1], Finish) and out[-1].outcome == 'aborted'
    assert out[-1].message.startswith('goal refused: ') and text in out[-1].message
    assert not rig.seq.busy and not rig.nonzero_commands()
    # the next, valid goal is served
    rig.finish = None
    rig.start()
    assert rig.seq.goal_active
    rig.run()
    assert rig.finish.converged


def test_working_volume_bounds_are_the_documented_ones():
    vol = WorkingVolume()
    assert vol.check_desired(S_STAR) is not None
    assert vol.problem([0.0, 0.0, 0.6, 0.0, 0.0]) == ''
    for s in ([0.51, 0.0, 0.5, 0.0, 0.0], [0.0, 0.51, 0.5, 0.0, 0.0],
              [0.0, 0.0, 0.09, 0.0, 0.0], [0.0, 0.0, 1.51, 0.0, 0.0]):
        assert 'working volume' in vol.problem(s)
    # the seam centre, not x_o, is bounded: x_o = S_x - u y_s
    assert vol.problem([0.05 - 2.0 * 0.3, 0.3, 0.5, 2.0, 0.0]) == ''


def test_divergence_aborts():
    rig = Rig(sign=-1.0, divergence_iterations=3, divergence_ratio=1.2, **FAST)
    rig.start()
    rig.run()
    assert rig.finish.outcome == 'aborted' and 'diverging' in rig.finish.message
    assert rig.finish.iterations <= 10


def test_max_iterations_goal_override_aborts():
    rig = Rig(**dict(FAST, gain=0.2))
    rig.start(max_iterations=3)
    rig.run()
    assert rig.finish.outcome == 'aborted'
    assert 'not converged after 3 iterations' in rig.finish.message
    assert rig.finish.iterations == 3


# -- stamps in the future and invalid stamps (issue 17) --------------------------------------

@pytest.mark.parametrize('stamp', [(T0 // NS + 3600, 0), (T0 // NS, 4294967295), (-1, 0),
                                   (2147483647, 4294967295)])
def test_one_future_or_invalid_stamp_never_moves_and_the_next_goal_works(stamp):
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000,
                  feature_max_age=2.0, max_lost_features=3)
    rig = Rig(**params)
    rig.start()
    fs = FeatureSet.from_parts(S_0, stamp, source='fuzz')
    out = rig.do(rig.seq.on_features(rig.now, fs))
    assert [a.level for a in out if isinstance(a, Log)] == ['warning']
    assert rig.seq.rejected == 1
    rig.run(limit=30.0)
    # nothing moved; the normal stale stop counted lost sets until the goal aborted
    assert not rig.nonzero_commands()
    assert rig.finish.outcome == 'aborted' and 'no new features' in rig.finish.message
    t_finish = [t for t, a in rig.actions if isinstance(a, Finish)][0]
    assert (t_finish - T0) / NS == pytest.approx(3 * 2.0, abs=3 * TICK / NS + 1e-9)
    rig.close()
    # the controller still serves goals
    rig.stream_period = round(0.05 * NS)
    rig.next_stream = rig.now
    rig.start()
    rig.run(until=lambda: len(rig.nonzero_commands()) > 3)
    assert rig.seq.goal_active and rig.finish is None


def test_future_stamps_in_step_mode_are_not_fresh():
    rig = Rig(max_lost_features=2, capture_timeout=0.5, **FAST)
    rig.mutate = lambda fs: _fs(fs.s, fs.stamp + 3600 * NS)
    rig.start()
    rig.run()
    assert 'no features within capture_timeout' in rig.finish.message
    assert not rig.nonzero_commands() and rig.seq.rejected == 2


def test_a_burst_of_rejections_is_logged_once_and_summarised():
    rig = Rig(**dict(FAST, mode='continuous'))
    logs = []
    for k in range(10):
        logs += [a for a in rig.seq.on_features(rig.now, _fs(S_0, rig.now + 10 * NS))
                 if isinstance(a, Log)]
    assert len(logs) == 1 and 'in the future' in logs[0].text
    out = rig.seq.on_features(rig.now, _fs(S_0, rig.now))
    assert [a.text for a in out if isinstance(a, Log)] == [
        '10 feature sets rejected in a row (first: ' + logs[0].text.split(': ', 1)[1]
        .split('; holding')[0] + ')']
    assert rig.seq.rejected == 10
    assert rig.seq.status().rejected == 10
    # within max_future_stamp (clock skew) a stamp is accepted
    assert not [a for a in rig.seq.on_features(rig.now, _fs(S_0, rig.now + NS // 20))
                if isinstance(a, Log)]


def test_a_late_rejected_set_does_not_hide_the_next_goals_first_rejection():
    """A burst ends with its goal.

    The next goal's first rejection is logged with its own reason even when a late set of
    the last goal (after its end) was rejected too.
    """
    from dataclasses import replace
    rig = Rig(max_lost_features=1, capture_timeout=0.5, **FAST)

    def warnings(out):
        return [a.text for a in out if isinstance(a, Log) and a.level == 'warning']

    def negative(fs):
        return replace(fs, stamp=None, stamp_problem='header.stamp.sec = -1 (negative)')
    rig.mutate = lambda fs: _fs(fs.s, fs.stamp + 3600 * NS)
    rig.start()
    rig.run()
    assert 'no features within capture_timeout' in rig.finish.message
    assert sum('in the future' in t for _, a in rig.actions if isinstance(a, Log)
               for t in [a.text]) >= 1
    rig.close()
    late = warnings(rig.seq.on_features(rig.now, _fs(S_0, rig.now + 7200 * NS)))
    assert len(late) == 1 and 'in the future' in late[0]     # a new burst, between goals
    n = len(rig.actions)
    rig.mutate = negative
    rig.start()
    rig.run()
    logs = [a.text for _, a in rig.actions[n:] if isinstance(a, Log) and a.level == 'warning']
    assert any('feature set rejected' in t and 'negative' in t for t in logs), logs


def test_a_stale_backlog_from_before_a_continuous_goal_is_skipped_not_lost():
    """Sets measured before the goal and stale on arrival neither move nor abort it."""
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000,
                  max_lost_features=2, feature_max_age=0.3)
    rig = Rig(**params)
    rig.start()
    for age in (0.9, 0.6, 0.5):        # older than feature_max_age on arrival
        out = rig.do(rig.seq.on_features(rig.now, _fs(S_0, rig.now - round(age * NS))))
        assert not any(isinstance(a, Finish) for a in out)
    assert rig.seq.goal_active and not rig.nonzero_commands()
    rig.stream_period = round(0.05 * NS)
    rig.next_stream = rig.now
    rig.run(until=lambda: len(rig.nonzero_commands()) > 3)
    assert rig.seq.goal_active and rig.finish is None


def test_a_future_stamp_while_moving_stops_at_once():
    params = dict(FAST, mode='continuous', gain=0.05, max_iterations=100000)
    rig = Rig(stream_period=0.05, **params)
    rig.start()
    rig.run(until=lambda: len(rig.nonzero_commands()) > 3)
    out = rig.do(rig.seq.on_features(rig.now, _fs(S_0, rig.now + 3600 * NS)))
    assert any(isinstance(a, Stop) for a in out)
    assert rig.seq.state is ServoState.WAITING_FEATURES
    # the rejected set is not "the newest": the stream's next set moves again
    rig.run(until=lambda: np.any(rig.twist))
    assert np.any(rig.twist)


# -- teach, status ---------------------------------------------------------------------------

def test_teach_refuses_absurd_features_and_stamps_what_it_stores():
    seq = Sequencer(ServoParams())
    now = T0
    res = seq.teach(now)
    assert not res.success and 'no features received yet' in res.message
    for s, text in (([1e30, 0.0, 0.45, 0.8, 1.0], 'working volume'),
                    ([0.0, 0.0, 0.45, 50.0, 0.0], 'camera y axis'),
                    ([0.05, 0.0, math.inf, 0.8, 1.0], 'finite')):
        res = seq.teach(now, FeatureSet.from_parts(s, (0, 0)))
        assert not res.success and text in res.message and seq.taught is None
    # given features without stamps: stamped with the teach time
    res = seq.teach(now, FeatureSet.from_parts(S_STAR, (0, 0)))
    assert res.success and res.stamp == res.axis_stamp == res.seam_stamp == now
    # from the current features: their own stamps
    seq.on_features(now, FeatureSet(S_0, now - NS, True, '', now - 2 * NS, now - 3 * NS))
    res = seq.teach(now)
    assert res.success and (res.stamp, res.axis_stamp, res.seam_stamp) == (
        now - NS, now - 2 * NS, now - 3 * NS)
    np.testing.assert_array_equal(res.s, S_0)
    # stale current features are refused
    assert 'stale' in seq.teach(now + 10 * NS).message


def test_idle_heartbeat_and_no_heartbeat_during_a_goal():
    rig = Rig(status_period=1.0, answer_captures=False, capture_timeout=100.0, **FAST)
    beats = []
    for _ in range(5 * 50):
        rig.advance_to(rig.now + TICK)
        beats += rig.seq.tick(rig.now)
    assert len(beats) == 5 and all(b.state is ServoState.IDLE for b in beats)
    rig.start()
    during = []
    for _ in range(3 * 50):
        rig.advance_to(rig.now + TICK)
        during += rig.seq.tick(rig.now)
    assert during == []
    off = Sequencer(ServoParams(status_period=0.0))
    assert all(off.tick(T0 + k * NS) == [] for k in range(5))


def test_servo_params_hold_every_default_and_validate():
    p = ServoParams()
    assert (p.mode, p.interaction, p.gain, p.max_iterations, p.max_lost_features) == \
        ('step', 'mean', 0.5, 200, 3)
    assert p.max_linear_speed == 0.02 and p.max_angular_speed == pytest.approx(
        math.radians(5.0))
    assert p.criteria().position_tolerance == 1e-5
    assert p.criteria(position_tolerance=1e-4).position_tolerance == 1e-4
    with pytest.raises(ValueError, match='mode'):
        ServoParams(mode='jog')
    with pytest.raises(ValueError, match='gain_at_infinity'):
        ServoParams(gain_at_infinity=2.0)
    with pytest.raises(ValueError, match='one of'):
        ServoParams(interaction='avg')


# -- memory (issue 17: the soak grew ~37 KB per goal) ------------------------------------------

def _goal_through(rig):
    rig.finish = None
    rig.sync()
    rig.c_T_pipe = pose_from_features(S_0)
    rig.start()
    rig.run()
    assert rig.finish.converged
    rig.close()


def test_retained_state_stays_bounded_over_many_goals():
    rig = Rig(**dict(FAST, gain=3.5))
    for _ in range(10):                   # warm-up: caches, first allocations
        _goal_through(rig)
    size_10 = len(pickle.dumps(rig.seq))
    for _ in range(90):
        _goal_through(rig)
        rig.actions.clear()               # the test's own record, not the sequencer's
        rig.commands.clear()
    # everything the sequencer keeps, after 10 and after 100 goals (a few bytes: counters
    # and stamps are longer ints)
    assert len(pickle.dumps(rig.seq)) <= size_10 + 16
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for _ in range(40):
            _goal_through(rig)
            rig.actions.clear()
            rig.commands.clear()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, 'filename')
                if 'sequencer' in s.traceback[0].filename
                or 'control' in s.traceback[0].filename)
    # 40 goals: under 100 bytes per goal allocated and kept by the sequencer and the
    # session (the node grew by about 37 KB per goal before)
    assert grown < 4000, grown


def test_a_long_goal_keeps_constant_state():
    # the session keeps the previous and the best error, not a list per iteration
    rig = Rig(**dict(FAST, mode='continuous', gain=0.001, max_iterations=1_000_000,
                     position_tolerance=1e-9, angle_tolerance=1e-9))
    rig.stream_period = round(0.02 * NS)
    rig.start()
    rig.run(until=lambda: len(rig.of(Feedback)) >= 200)
    session = rig.seq._goal.session
    assert not any(isinstance(v, list) for v in vars(session).values())
