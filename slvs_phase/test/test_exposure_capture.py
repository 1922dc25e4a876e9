"""Exposure control and HDR capture wired through the capture worker and the decoder (no ROS).

The driver's statistics from its own frames, the planner, the worker running an HDR bracket
(one sequence per exposure, all or nothing) and following the controller, and the
decoder's CaptureAssembler fusing a bracket into one map.
"""

import math

import numpy as np
import pytest

from slvs_phase import decode as D
from slvs_phase import patterns as P
from slvs_phase.acquisition.base import Frame, FrameSource, FrameTimeout, Projector
from slvs_phase.acquisition.exposure import (
    capture_statistics, ExposureParams, ExposurePlanner, member_statistics, SequenceStats)
from slvs_phase.acquisition.sequencer import SequencerConfig
from slvs_phase.acquisition.worker import CaptureWorker, Settings
from slvs_phase.decode_sequence import CaptureAssembler, FrameMeta, SequenceAssembler

PS = P.default_pattern_set()
H, W = 48, 80


def scene():
    """Projector columns and a reflectance with a 30:1 highlight (as test_hdr_exposure)."""
    yy, xx = np.mgrid[0:H, 0:W]
    up = 40.0 + 820.0 * xx / (W - 1) + 0.5 * yy
    r = 0.1 + 3.0 * np.exp(-((xx - W / 2) ** 2) / (2 * 6.0 ** 2))
    return up, r


def render(exposure, rng, noise=2.0):
    """8-bit frames at relative `exposure`: A = 1.1 B + 3, B = 60 DN x r x exposure."""
    up, r = scene()
    b = 60.0 * r * exposure
    return P.render_frames(PS, up, 1.1 * b + 3.0, b, noise, rng, np.uint8)


# -- statistics ------------------------------------------------------------------------

def test_member_statistics_measure_modulation_and_saturation():
    rng = np.random.default_rng(1)
    up, r = scene()
    frames = render(1.0, rng, noise=0.0)
    sat, mod = member_statistics(frames, PS.patterns())
    b = 60.0 * r
    truth_sat = (2.1 * b + 3.0) >= 254.5               # the cosine's peak clips
    # saturation is seen where a frame reaches full scale (the peak may fall between steps)
    assert np.all(sat[~truth_sat] == False)             # noqa: E712 (array compare)
    assert sat[truth_sat].mean() > 0.8
    ok = ~sat
    np.testing.assert_allclose(mod[ok], b[ok], atol=0.6)   # 8-bit rounding only
    # a large frame is read on a subsample of about STATS_PIXELS
    big = [np.tile(f, (8, 8)) for f in frames]
    s2, m2 = member_statistics(big, PS.patterns(), max_pixels=H * W)
    assert s2.size <= 2 * H * W


def test_capture_statistics_of_a_bracket_describe_the_fused_map():
    rng = np.random.default_rng(2)
    short = member_statistics(render(0.1, rng), PS.patterns())
    long_ = member_statistics(render(6.4, rng), PS.patterns())
    one = capture_statistics([long_])
    both = capture_statistics([short, long_])
    assert one.saturated / one.lit > 0.2                # the highlight clips in the long one
    assert both.saturated == 0                          # ... but not in the short one
    assert both.lit >= one.lit - one.saturated
    assert math.isfinite(both.modulation_p90_dn)
    with pytest.raises(ValueError, match='at least one'):
        capture_statistics([])
    with pytest.raises(ValueError, match='one pattern per frame'):
        member_statistics(render(1.0, rng)[:3], PS.patterns())


def test_planner_leaves_the_camera_alone_unless_asked():
    off = ExposurePlanner(ExposureParams())
    assert not off.active and off.plan() == (None,)
    assert off.observe([]) is None
    hdr = ExposurePlanner(ExposureParams(hdr_exposures=2, hdr_ratio=4.0), initial=0.008)
    assert hdr.active and hdr.plan() == pytest.approx((0.004, 0.016))
    assert hdr.observe([]) is None                      # no control: fixed bracket
    ctl = ExposurePlanner(ExposureParams(), control=True, initial=0.008)
    assert ctl.plan() == (0.008,)


# -- the worker with a camera whose light follows its exposure -------------------------------

class ExposedRig(Projector, FrameSource):
    """Frames of `scene()` at the exposure set (1 = `nominal` s); `fail_at` loses frames."""

    def __init__(self, nominal=0.008, fail_at=None, seed=3):
        self.nominal = nominal
        self.exposure = nominal
        self.exposures = []
        self.fail_at = fail_at               # (sequence_id, index) that never arrives
        self.rng = np.random.default_rng(seed)
        self.cache = {}
        self.sid = None
        self.pattern = None

    def open(self, pattern_set=None):  # noqa: A003 (the backend interface)
        pass

    def begin(self, sequence_id, count):
        self.sid = sequence_id
        self.exposures.append(self.exposure)

    def set_exposure(self, exposure_s):
        self.exposure = exposure_s

    def show(self, pattern):
        self.pattern = pattern

    def grab(self, timeout):
        if (self.sid, self.pattern.index) == self.fail_at:
            raise FrameTimeout('frame lost')
        key = round(self.exposure / self.nominal, 9)
        if key not in self.cache:
            self.cache[key] = render(key, self.rng)
        return Frame(self.cache[key][self.pattern.index], 1000 * self.pattern.index + 1)


def run_worker(rig, planner, n):
    published, logs = [], []
    settings = Settings(PS, SequencerConfig(frame_timeout_s=0.1, max_retries=0))
    w = CaptureWorker(lambda ps: (rig, rig), lambda: settings,
                      lambda res, ps: published.append(res), log_info=logs.append,
                      exposure=planner)
    w.start()
    try:
        results = [w.capture(wait_s=30) for _ in range(n)]
    finally:
        assert w.stop()
    return results, published, logs


def test_worker_captures_an_hdr_bracket_all_or_nothing():
    rig = ExposedRig(fail_at=(4, 5))       # capture 2's second exposure loses a frame
    planner = ExposurePlanner(ExposureParams(hdr_exposures=2, hdr_ratio=4.0), initial=0.008)
    results, published, _ = run_worker(rig, planner, 3)
    assert [r.success for r in results] == [True, False, True]
    assert 'exposure 2 of 2' in results[1].message
    assert [(p.sequence_id, p.exposure_index, p.exposure_count) for p in published] == \
        [(1, 0, 2), (2, 1, 2), (5, 0, 2), (6, 1, 2)]
    assert [p.exposure_time for p in published[:2]] == pytest.approx([0.004, 0.016])
    assert rig.exposures[:2] == pytest.approx([0.004, 0.016])


def test_worker_control_backs_off_a_saturated_exposure_within_bounds():
    rig = ExposedRig()
    params = ExposureParams(min_exposure=1e-4, max_exposure=0.1, target_modulation_dn=60.0,
                            max_step=4.0)
    planner = ExposurePlanner(params, control=True, initial=0.064)   # x 8: the flanks clip
    results, published, logs = run_worker(rig, planner, 6)
    assert all(r.success for r in results)
    logs = [m for m in logs if m.startswith('exposure ')]
    assert len(logs) == 6                                         # one line per capture
    ex = [p.exposure_time for p in published]
    assert ex[0] == pytest.approx(0.064)
    steps = [b / a for a, b in zip(ex, ex[1:])]
    assert all(1 / 4 - 1e-9 <= s <= 4 + 1e-9 for s in steps)   # bounded per capture
    assert 'saturated' in logs[0] and ex[1] < ex[0]
    last = capture_statistics([member_statistics(rig.cache[round(ex[-1] / 0.008, 9)],
                                                 PS.patterns())])
    assert last.saturated / last.lit <= params.max_saturated
    assert 'kept' in logs[-1]                                     # settled


# -- the decoder side: a bracket in, one fused map out ----------------------------------------

def meta(sid, index, k, n, exposure):
    p = PS.patterns()[index]
    return FrameMeta(sequence_id=sid, index=index, count=PS.count, group=p.group,
                     period_px=p.period_px, steps=p.steps, step=p.step, width_px=PS.width,
                     height_px=PS.height,
                     group_periods_px=tuple(g.period_px for g in PS.groups),
                     group_steps=tuple(g.steps for g in PS.groups),
                     stamp_sec=sid, stamp_nanosec=1000 * index, frame_id='cam',
                     exposure_time=exposure, exposure_index=k, exposure_count=n)


def feed(asm, caps, sid, k, n, exposure, frames, stop_at=None):
    events = []
    for i in range(PS.count if stop_at is None else stop_at):
        events += caps.feed(asm.add(meta(sid, i, k, n, exposure), frames[i]))
    return events


def test_capture_assembler_fuses_a_bracket_and_drops_a_broken_one():
    rng = np.random.default_rng(6)
    low, high = render(0.1, rng), render(6.4, rng)
    asm, caps = SequenceAssembler(D.DecoderParams(backend='numpy')), CaptureAssembler()
    assert feed(asm, caps, 10, 0, 2, 0.001, low) == []          # held until the last
    assert caps.in_progress == (10, 1, 2)
    ev = feed(asm, caps, 11, 1, 2, 0.064, high)
    assert [e.kind for e in ev] == ['map']
    fused = ev[0]
    assert fused.sequence_id == 11 and fused.stamp_ns == 11 * 10**9 + 1000 * (PS.count - 1)
    singles = [D.decode(f, PS, D.DecoderParams(backend='numpy')) for f in (low, high)]
    assert fused.result.n_valid > max(s.n_valid for s in singles)
    assert sum(fused.exposure_pixels) == fused.result.n_valid
    # the fused B' is in DN of the last exposure: the short one's scaled by 0.064 / 0.001
    src0 = singles[0].valid & ~singles[1].valid
    np.testing.assert_allclose(fused.result.modulation[src0],
                               64.0 * singles[0].modulation[src0], rtol=1e-5)
    up, _ = scene()
    v = fused.result.valid
    assert np.sqrt(np.mean((fused.result.up[v] - up[v]) ** 2)) < 0.5
    assert fused.result.n_valid + fused.result.n_low_modulation + \
        fused.result.n_order_inconsistent + fused.result.n_saturated == H * W
    # a member broken half-way drops the capture; its later member is ignored
    feed(asm, caps, 12, 0, 2, 0.001, low)
    ev = feed(asm, caps, 13, 1, 2, 0.064, high, stop_at=4)
    ev += caps.feed(asm.add(meta(14, 0, 0, 1, 0.0), low[0]))   # a newer sequence begins
    kinds = [(e.kind, e.cause) for e in ev]
    assert ('dropped', 'superseded') in kinds and ('dropped', 'hdr') in kinds
    assert caps.dropped == 1 and caps.in_progress is None
    # exposure 2 without exposure 1 is ignored; a single-exposure map passes unchanged
    ev = feed(asm, caps, 20, 1, 2, 0.064, high)          # (it supersedes sequence 14)
    assert [(e.kind, e.cause) for e in ev] == [('dropped', 'superseded'), ('ignored', '')]
    ev = feed(asm, caps, 21, 0, 1, 0.0, high)
    assert [e.kind for e in ev] == ['map'] and ev[0].exposure_pixels == ()
    # a member out of place (a gap in the ids) drops the capture
    feed(asm, caps, 30, 0, 2, 0.001, low)
    ev = feed(asm, caps, 32, 1, 2, 0.064, high)
    assert [(e.kind, e.cause) for e in ev][0] == ('dropped', 'hdr')
    assert caps.dropped == 2


def test_exposure_fields_must_be_constant_within_a_sequence():
    rng = np.random.default_rng(7)
    f = render(1.0, rng)
    asm = SequenceAssembler(D.DecoderParams(backend='numpy'))
    ev = asm.add(meta(1, 0, 0, 2, 0.004), f[0])
    ev += asm.add(meta(1, 1, 0, 2, 0.016), f[1])
    assert [e.cause for e in ev] == ['metadata']
    ev = asm.add(meta(2, 0, 2, 2, 0.004), f[0])
    assert [e.cause for e in ev] == ['metadata'] and 'outside its capture' in ev[0].reason


@pytest.mark.parametrize('exposure', [0.5, 2.0, 3.0])
def test_stats_from_a_decoded_result_agree_with_the_driver_side(exposure):
    # the driver reads its frames, not the map; it sees what the decoder would
    rng = np.random.default_rng(8)
    frames = render(exposure, rng)
    from_frames = capture_statistics([member_statistics(frames, PS.patterns())])
    from_map = SequenceStats.from_result(D.decode(frames, PS, D.DecoderParams(backend='numpy')))
    assert from_frames.saturated == from_map.saturated
    assert from_frames.lit == pytest.approx(from_map.lit, rel=0.15)
    assert from_frames.modulation_p90_dn == pytest.approx(from_map.modulation_p90_dn, rel=0.05)


def test_control_moves_the_whole_bracket():
    rig = ExposedRig()
    params = ExposureParams(min_exposure=1e-4, max_exposure=1.0, hdr_exposures=2,
                            hdr_ratio=4.0)
    planner = ExposurePlanner(params, control=True, initial=0.128)   # both members clip
    results, published, logs = run_worker(rig, planner, 4)
    assert all(r.success for r in results)
    pairs = [(a.exposure_time, b.exposure_time)
             for a, b in zip(published[::2], published[1::2])]
    assert all(b == pytest.approx(4 * a) for a, b in pairs)          # ratio kept
    assert pairs[1][0] < pairs[0][0]                                   # backed off
    assert sum(m.startswith('exposure ') for m in logs) == 4
    # the fused view of the last bracket keeps its saturation within the bound
    f = [rig.cache[round(e / 0.008, 9)] for e in pairs[-1]]
    st = capture_statistics(member_statistics(x, PS.patterns()) for x in f)
    assert st.saturated / st.lit <= params.max_saturated


def test_fused_result_refuses_bad_modulation_scales():
    from slvs_phase.hdr import fused_result
    r = D.decode(render(1.0, np.random.default_rng(9)), PS, D.DecoderParams(backend='numpy'))
    for bad in ([1.0], [1.0, 0.0], [1.0, math.nan]):
        with pytest.raises(ValueError, match='modulation_scales'):
            fused_result([r, r], bad)
    same, _ = fused_result([r])
    assert np.array_equal(same.valid, r.valid) and same.n_saturated == r.n_saturated
