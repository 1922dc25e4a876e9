"""The demo's `--desired model [--calibrate]` plumbing, without starting a graph.

Plain pytest: SimRun is only constructed (no node, no DDS participant).
"""

from dataclasses import replace

import numpy as np
import pytest
from slvs_bringup import demo
from slvs_bringup.simrun import SimRun
from slvs_phase.calibration import save_rig
from slvs_phase.features import features_from_pose
from slvs_phase.geometry import invert_pose


@pytest.fixture(scope='module')
def sim(tmp_path_factory):
    return SimRun('sim_twist', str(tmp_path_factory.mktemp('demo') / 'run'), 4, seed=2)


def test_parser_defaults_keep_the_taught_route():
    ns = demo.build_parser().parse_args([])
    assert ns.desired == 'taught' and not ns.calibrate
    ns = demo.build_parser().parse_args(['--desired', 'model', '--calibrate', '--points', '3'])
    assert ns.desired == 'model' and ns.calibrate and ns.points == 3
    assert ns.servo_timeout is None and not ns.tcp_calibrated


def test_projector_distortion_shift():
    from slvs_phase.calibration import default_rig
    p = default_rig(2).projector
    assert demo.projector_distortion_shift_px(p) == 0.0
    p.dist = np.array([1e-4, 0.0, 0.0, 0.0, 0.0])
    # k1 r^2 at the image corner farthest from the principal point, px
    corners = [(x, y) for x in (0, p.width - 1) for y in (0, p.height - 1)]
    r2 = max(((x - p.cx) / p.fx) ** 2 + ((y - p.cy) / p.fy) ** 2 for x, y in corners)
    expect = max(1e-4 * r2 * np.hypot(x - p.cx, y - p.cy) for x, y in corners
                 if ((x - p.cx) / p.fx) ** 2 + ((y - p.cy) / p.fy) ** 2 == r2)
    assert demo.projector_distortion_shift_px(p) == pytest.approx(expect, rel=1e-6)


def test_calibrate_needs_the_model_route(capsys):
    assert demo.main(['--calibrate']) == 2
    assert '--desired model' in capsys.readouterr().err


def test_model_desired_from_the_true_rig_is_what_the_camera_sees(sim):
    """With the true rig, s* of point k is what the camera sees with the torch at point k.

    The features of the true pipe in the camera when the true torch is exactly at point k (the
    taught s* without extraction errors).
    """
    sc = sim.scenario
    for k in range(len(sim.path)):
        world_T_c = sim.exact_pose(k) @ sc.rig_true.e_T_c     # sim_twist: no robot errors
        seen = features_from_pose(invert_pose(world_T_c) @ sc.world_T_pipe_true)
        np.testing.assert_allclose(sim.model_desired(k, sc.rig_true), seen, atol=1e-12)


def test_model_desired_uses_the_rig_file(sim, tmp_path):
    s_nominal = sim.model_desired(0)
    np.testing.assert_array_equal(s_nominal, sim.model_desired(0, sim.scenario.rig_nominal))
    # a rig whose hand-eye is the true one changes s* by the hand-eye error
    rig = replace(sim.scenario.rig_nominal, e_T_c=sim.scenario.rig_true.e_T_c)
    f = tmp_path / 'rig.yaml'
    save_rig(rig, str(f))
    other = SimRun('sim_twist', str(tmp_path / 'run'), 4, seed=2)
    other.use_rig_file(str(f))
    np.testing.assert_allclose(other.model_desired(0), other.model_desired(0, rig), atol=1e-12)
    assert np.max(np.abs(other.model_desired(0)[:3] - s_nominal[:3])) > 1e-4


def test_optimizer_route_is_checked(sim):
    with pytest.raises(ValueError, match='taught'):
        sim.optimizer(None, desired='learned')


def test_rig_errors_of_the_truth_are_zero(sim):
    e = demo.rig_errors(sim.scenario.rig_true, sim.scenario.rig_true)
    assert max(e.values()) < 1e-9
    n = demo.rig_errors(sim.scenario.rig_nominal, sim.scenario.rig_true)
    # the injected errors (slvs_bringup.evaluation.ErrorMagnitudes defaults)
    assert n['camera_focal_pct'] == pytest.approx(0.5 / 0.995, rel=1e-6) or \
        n['camera_focal_pct'] == pytest.approx(0.5 / 1.005, rel=1e-6)
    assert n['camera_pp_px'] == pytest.approx(2.0, rel=1e-9)
    assert n['e_T_c_mm'] == pytest.approx(1.0, rel=1e-9)
    assert n['e_T_c_deg'] == pytest.approx(0.5, rel=1e-6)


def test_calibrate_cell_calibrates_the_tcp(sim, tmp_path, monkeypatch):
    """The TCP step of `--calibrate` (the board views stubbed by the nominal rig).

    The calibrated e_T_t is nearer the true tool than the nominal one's 0.5 mm, the figures
    name it, and a second call with the same truth reuses the calibration.
    """
    class _Res:
        camera_rms = projector_rms = rms_px = 0.0
        views = []

    def fake_cell(truth, nominal, folder, seed=0, progress=print):
        save_rig(nominal, str(tmp_path / 'cal' / 'rig.yaml'))
        return nominal, _Res(), _Res()

    monkeypatch.setattr(demo.calibrate, 'calibrate_simulated_cell', fake_cell)
    lines = []
    figures = demo.calibrate_cell(sim, str(tmp_path / 'cal'), lines.append)
    assert figures['tcp_touches'] == 8 and figures['tcp_rms_mm'] < 0.15  # operator 0.05 mm/axis
    assert figures['nominal_vs_true']['e_T_t_mm'] == pytest.approx(0.5, rel=1e-6)
    assert figures['calibrated_vs_true']['e_T_t_mm'] < 0.1     # exact robot (sim_twist)
    assert any('touch-ups' in s for s in demo.format_calibration(figures))
    again = demo.calibrate_cell(sim, str(tmp_path / 'cal'), lines.append)
    assert any('reusing' in s for s in lines)
    assert again['calibrated_vs_true']['e_T_t_mm'] == figures['calibrated_vs_true']['e_T_t_mm']


def test_exposure_modes_set_real_trigger_driver_parameters():
    """Each `--exposure` choice overrides only parameters trigger_driver declares."""
    import os
    import yaml
    cfg = os.path.join(os.path.dirname(demo.__file__), '..', '..', 'slvs_phase', 'config',
                       'trigger_driver.yaml')
    with open(cfg) as f:
        declared = yaml.safe_load(f)['/**']['ros__parameters']
    assert demo.exposure_overrides('fixed') == {}
    for mode in demo.EXPOSURE_MODES:
        for name, value in demo.exposure_overrides(mode).get('trigger_driver', {}).items():
            assert name in declared, name
            assert type(value) is type(declared[name]), (name, value)
    assert demo.build_parser().parse_args(['--exposure', 'hdr']).exposure == 'hdr'
    with pytest.raises(ValueError, match='exposure must be one of'):
        demo.exposure_overrides('auto')
