"""Accuracy against the simulator's ground truth on rendered, decoded images.

Realistic noise: 8-bit, read noise 2 DN (+ shot noise), modulation 80 DN at normal
incidence, 10 + 10 phase steps, 1280 x 1024. The bounds are the issue's 1-sigma figures
(axis point 0.02 mm, direction 0.01 deg, seam y 0.05 mm) applied to the RMS error over a
few renders (RMS includes any bias, so it bounds the 1-sigma error from above in
expectation); bench/bench_features.py reports the 50-render figures.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slvs_phase.calibration import default_rig, Rig
from slvs_phase.decode import decode
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.geometry import make_pose
from slvs_phase.patterns import default_pattern_set

render = pytest.importorskip('slvs_sim.render')
scene = pytest.importorskip('slvs_sim.scene')
gt = pytest.importorskip('slvs_sim.ground_truth')

DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)
INITIAL = (0.03, 0.0, 0.5, 0.5, -0.2)


def rotated_rig(angle_deg, axis=(0.4, 1.0, -0.3)):
    rig = default_rig(2)
    if angle_deg == 0:
        return rig
    ax = np.asarray(axis, float) / np.linalg.norm(axis)
    p_R_c = Rotation.from_rotvec(np.radians(angle_deg) * ax).as_matrix().T
    return Rig(rig.camera, rig.projector, make_pose(p_R_c, -p_R_c @ [-0.1, 0.0, 0.0]),
               rig.e_T_c, rig.e_T_t)


def errors(rig, s, n, seed, method='generatrix'):
    ps = default_pattern_set()
    ren = render.Renderer(rig, scene.PipeScene(), ps, noise=render.Noise())
    rng = np.random.default_rng(seed)
    T = pose_from_features(s, roll=0.3)
    geom = ren.geometry(T)
    true = gt.features(T)
    d0 = np.array([true[3], 1.0, true[4]]) / math.hypot(1.0, math.hypot(true[3], true[4]))
    out = []
    for _ in range(n):
        res = extract(decode(ren.frames(geom, rng), ps).up, rig, ExtractionParams(method=method))
        assert res.valid, res.reason
        e = res.s - true
        d = res.axis.direction
        ang = math.degrees(math.acos(min(1.0, abs(float(d @ d0)))))
        out.append((math.hypot(e[0], e[2]), ang, e[1]))
    return np.sqrt(np.mean(np.square(out), axis=0))


@pytest.mark.parametrize('s', [DESIRED, INITIAL], ids=['desired', 'initial'])
def test_parallel_rig_accuracy(s):
    point, ang, seam_y = errors(default_rig(2), s, 6, seed=11)
    assert point <= 0.02e-3
    assert ang <= 0.01
    assert abs(seam_y) <= 0.05e-3


@pytest.mark.parametrize('angle', [5.0, 10.0])
def test_rotated_projector_accuracy(angle):
    for s in (DESIRED, INITIAL):
        point, ang, seam_y = errors(rotated_rig(angle), s, 3, seed=12)
        assert point <= 0.02e-3
        assert ang <= 0.01
        assert abs(seam_y) <= 0.05e-3


def twist_pose(xi):
    """Return the SE(3) exponential of a twist (v, omega) as a 4 x 4.

    First order in the small twists used here is not enough for a 1e-6 comparison, so
    this is the exact exponential.
    """
    v, om = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    th = np.linalg.norm(om)
    R = Rotation.from_rotvec(om).as_matrix()
    if th < 1e-12:
        V = np.eye(3)
    else:
        K = np.array([[0, -om[2], om[1]], [om[2], 0, -om[0]], [-om[1], om[0], 0]]) / th
        V = np.eye(3) + (1 - math.cos(th)) / th * K + (th - math.sin(th)) / th * K @ K
    return make_pose(R, V @ v)


def test_features_follow_small_camera_motions():
    """Move the camera by small twists: the extracted features move as the truth does."""
    rig = default_rig(2)
    ren = render.Renderer(rig, scene.PipeScene(), default_pattern_set(), noise=None)
    T0 = pose_from_features(DESIRED, roll=0.3)
    s0 = extract(ren.geometry(T0).U_p, rig).s
    twists = np.diag([1e-3, 1e-3, 1e-3, 3e-3, 3e-3, 3e-3])
    for xi in list(twists) + [np.array([0.5e-3, -0.7e-3, 0.4e-3, 2e-3, -1e-3, 2.5e-3])]:
        # the camera moves by exp(xi) in its own frame: c1_T_pipe = exp(xi)^-1 c0_T_pipe
        T1 = np.linalg.inv(twist_pose(xi)) @ T0
        res = extract(ren.geometry(T1).U_p, rig)
        assert res.valid, res.reason
        ds_true = gt.features(T1) - gt.features(T0)
        ds = res.s - s0
        assert np.max(np.abs(ds_true)) > 1e-4  # the motion is seen
        tol = np.array([1e-6, 30e-6, 1e-6, 2e-6, 2e-6])  # seam y: point-sampled gap edges
        assert np.all(np.abs(ds - ds_true) <= tol), (xi, ds - ds_true)
