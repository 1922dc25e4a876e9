"""Imperfect joints and the surface albedo against independent references.

Ovality, high-low, kink, varying gap and tacks against a per-pixel root finder; the
reference axis the ground truth uses.
"""

import math

import numpy as np
import pytest
from scipy.optimize import brentq
from slvs_phase.calibration import default_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_sim.render import Radiometry, Renderer
from slvs_sim.scene import PipeScene
from slvs_sim.world import load_world

S_DESIRED = [0.05, 0.0, 0.45, 0.8, 1.0]
S_UW0 = [0.0, 0.0, 0.45, 0.0, 0.0]
IMPERFECT = {'ovality': 0.01, 'ovality_angle': 0.4, 'ovality_angle_b': 1.7,
             'high_low': 0.0005, 'high_low_angle': 2.0, 'kink': math.radians(0.5),
             'kink_angle': 0.6}


@pytest.fixture(scope='module')
def rig():
    r = default_rig(2)
    r.camera = r.camera.scaled(2)
    return r


def reference_hit(rig, scene, c_T_pipe, U, V):
    """First surface point of pixel (U, V) on the oval, misaligned pipes, or None.

    Root-finds the implicit ellipse of each pipe along the ray; returns (t, pipe point).
    """
    cam = rig.camera
    ray = np.array([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, 1.0])
    pipe_T_c = np.linalg.inv(c_T_pipe)
    best = None
    for side in (-1, 1):
        part_T_pipe = np.linalg.inv(scene.pipe_T_part(side))
        phi = scene.ovality_angle if side < 0 else scene.ovality_angle_b
        a = scene.radius * (1 + scene.ovality / 2)
        b = scene.radius * (1 - scene.ovality / 2)

        def F(t):
            Xp = pipe_T_c[:3, :3] @ (t * ray) + pipe_T_c[:3, 3]
            Xj = part_T_pipe[:3, :3] @ Xp + part_T_pipe[:3, 3]
            x = math.cos(phi) * Xj[0] + math.sin(phi) * Xj[1]
            y = -math.sin(phi) * Xj[0] + math.cos(phi) * Xj[1]
            return (x / a) ** 2 + (y / b) ** 2 - 1.0

        ts = np.linspace(0.05, 1.5, 3001)
        f = np.array([F(t) for t in ts])
        k = np.flatnonzero(f < 0)
        if k.size == 0:
            continue
        t = brentq(F, ts[k[0] - 1], ts[k[0]], xtol=1e-15)
        Xp = pipe_T_c[:3, :3] @ (t * ray) + pipe_T_c[:3, 3]
        g = float(scene.gap_at(math.atan2(Xp[1], Xp[0])))
        if side * Xp[2] >= g / 2 and (best is None or t < best[0]):
            best = (t, Xp)
    return best


@pytest.mark.parametrize('s, roll', [(S_DESIRED, 0.0), (S_UW0, 0.9)])
def test_oval_misaligned_pipes_match_per_pixel_root_finding(rig, s, roll):
    scene = PipeScene(**IMPERFECT)
    r = Renderer(rig, scene, default_pattern_set(), noise=None)
    T = pose_from_features(s, roll)
    g = r.geometry(T)
    rng = np.random.default_rng(21)
    V, U = np.nonzero(g.pipe_mask)
    checked = 0
    p_T_pipe = rig.p_T_c @ T
    for i in rng.choice(U.size, 150, replace=False):
        hit = reference_hit(rig, scene, T, U[i], V[i])
        assert hit is not None
        t, Xp = hit
        assert g.depth[V[i], U[i]] == pytest.approx(t, abs=1e-9)
        assert g.z_pipe[V[i], U[i]] == pytest.approx(Xp[2], abs=1e-9)
        if g.lit_mask[V[i], U[i]]:
            uvw = rig.projector.K @ (p_T_pipe[:3, :3] @ Xp + p_T_pipe[:3, 3])
            assert g.U_p[V[i], U[i]] == pytest.approx(uvw[0] / uvw[2], abs=1e-6)
            checked += 1
    assert checked > 50
    # and the perturbation is visible: U_p differs from the perfect joint's by pixels
    g0 = Renderer(rig, PipeScene(), default_pattern_set(), noise=None).geometry(T)
    both = g.lit_mask & g0.lit_mask
    assert np.nanmax(np.abs(g.U_p - g0.U_p)[both]) > 0.5


def test_high_low_steps_the_surface_at_the_seam(rig):
    """Across the seam, the radial step of the surface is the configured high-low."""
    scene = PipeScene(high_low=0.0005, high_low_angle=0.0)
    r = Renderer(rig, scene, default_pattern_set(), noise=None)
    T = pose_from_features(S_UW0)          # the camera looks at theta = 0
    g = r.geometry(T)
    cam = rig.camera
    V, U = np.nonzero(g.pipe_mask)
    X = np.column_stack([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, np.ones(U.size)])
    X *= g.depth[V, U][:, None]
    P = (np.linalg.inv(T) @ np.column_stack([X, np.ones(U.size)]).T)[:3]
    near = np.abs(np.arctan2(P[1], P[0])) < 0.05
    rho = np.hypot(P[0], P[1])
    a = near & (P[2] < 0) & (P[2] > -0.004)
    b = near & (P[2] > 0) & (P[2] < 0.004)
    # B's axis is at +hl/2 along x (towards the camera at theta = 0), A's at -hl/2
    step = (rho[b] - 0.5 * 0.0005).mean() - (rho[a] + 0.5 * 0.0005).mean()
    assert abs(step) < 2e-5
    assert rho[b].mean() - rho[a].mean() == pytest.approx(0.0005, abs=3e-5)


def test_gap_width_varies_around_the_circumference():
    rig = default_rig(2)                                  # 1280 x 1024: 0.28 mm / px
    scene = PipeScene(gap=0.002, gap_variation=0.0005, gap_angle=0.0)
    r = Renderer(rig, scene, default_pattern_set(), noise=None)
    widths = {}
    for theta in (0.0, math.pi):                          # widest and narrowest
        T = pose_from_features(S_UW0, roll=-theta)
        g = r.geometry(T)
        cam = rig.camera
        col = int(cam.cx)
        z = g.z_pipe[:, col]
        a = np.nanmax(np.where(z < 0, z, np.nan))
        b = np.nanmin(np.where(z > 0, z, np.nan))
        widths[theta] = b - a
        # the groove rows' count: gap width over the row pitch at the axis distance
        rows = g.groove_mask[:, col].sum()
        pitch = (0.45 - 0.051) / cam.fy
        assert rows * pitch == pytest.approx(float(scene.gap_at(theta)), abs=1.5 * pitch)
    assert widths[0.0] == pytest.approx(0.0025, abs=0.0003)
    assert widths[math.pi] == pytest.approx(0.0015, abs=0.0003)


def test_tacks_bridge_the_gap(rig):
    scene = PipeScene(tacks=1, tack_angle=0.0, tack_length=0.006, tack_height=0.001)
    r = Renderer(rig, scene, default_pattern_set(), noise=None)
    T = pose_from_features(S_UW0)                 # looking at theta = 0
    g = r.geometry(T)
    g0 = Renderer(rig, PipeScene(), default_pattern_set(), noise=None).geometry(T)
    cam = rig.camera
    in_gap = g.pipe_mask & (np.abs(np.nan_to_num(g.z_pipe, nan=1.0)) < 0.001)
    assert in_gap.sum() > 20 and not (g0.pipe_mask & (np.abs(np.nan_to_num(
        g0.z_pipe, nan=1.0)) < 0.001)).any()
    # the bridged columns span the tack's arc (6 mm at 0.4 m from the camera)
    cols = np.flatnonzero(in_gap.any(axis=0))
    span_m = (cols.max() - cols.min() + 1) * (0.45 - 0.051) / cam.fx
    assert span_m == pytest.approx(0.006, rel=0.35)
    # the tack is lit and carries fringes; the groove remains beside it
    assert (g.lit_mask & in_gap).sum() > 0.8 * in_gap.sum()
    assert g.groove_mask.sum() > 0 and g.groove_mask.sum() < g0.groove_mask.sum()
    # points on the tack: above the pipe radius by up to its height
    V, U = np.nonzero(in_gap)
    X = np.column_stack([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, np.ones(U.size)])
    X *= g.depth[V, U][:, None]
    P = (np.linalg.inv(T) @ np.column_stack([X, np.ones(U.size)]).T)[:3]
    h = np.hypot(P[0], P[1]) - 0.051
    assert h.max() == pytest.approx(0.001, abs=1.5e-4) and h.min() >= -1e-6


def test_albedo_field_scales_diffuse_light_and_ambient(rig):
    scene = PipeScene(albedo_variation=0.3, albedo_length=0.01, albedo_seed=4, ink_marks=3,
                      ink_albedo=0.3, ink_width=0.01)
    T = pose_from_features(S_DESIRED)
    g = Renderer(rig, scene, default_pattern_set(), noise=None).geometry(T)
    g0 = Renderer(rig, PipeScene(), default_pattern_set(), noise=None).geometry(T)
    cam = rig.camera
    V, U = np.nonzero(g.lit_mask)
    X = np.column_stack([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, np.ones(U.size)])
    X *= g.depth[V, U][:, None]
    P = (np.linalg.inv(T) @ np.column_stack([X, np.ones(U.size)]).T)[:3]
    alb = scene.albedo(np.arctan2(P[1], P[0]), P[2])
    np.testing.assert_allclose(g.shading[V, U] / g0.shading[V, U], alb, rtol=1e-9)
    np.testing.assert_allclose(g.ambient[V, U] / g0.ambient[V, U], alb, rtol=1e-9)
    # the field: RMS log albedo as configured (over a large sample of the surface)
    th = np.random.default_rng(0).uniform(-np.pi, np.pi, 20000)
    zz = np.random.default_rng(1).uniform(-0.1, 0.1, 20000)
    la = np.log(PipeScene(albedo_variation=0.3, albedo_length=0.01, albedo_seed=4)
                .albedo(th, zz))
    assert np.std(la) == pytest.approx(0.3, rel=0.25)
    # ink: inside the marks the albedo is multiplied by ink_albedo
    ink_only = PipeScene(ink_marks=3, ink_albedo=0.3, ink_width=0.01, albedo_seed=4)
    vals = np.unique(np.round(ink_only.albedo(th, zz), 9))
    assert set(vals) <= {0.3, 1.0, 0.09, 0.027} and 0.3 in vals


def test_reference_axis_is_the_bisector_of_the_two_pipes():
    scene = PipeScene(**IMPERFECT)
    (pa, da), (pb, db) = scene.axes()
    # the pipe frame z axis bisects the two axes and passes midway between their seam points
    bis = (da + db) / np.linalg.norm(da + db)
    np.testing.assert_allclose(bis, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(0.5 * (pa + pb), 0.0, atol=1e-12)
    assert math.degrees(math.acos(da @ db)) == pytest.approx(0.5, abs=1e-9)
    assert np.linalg.norm(pb - pa) == pytest.approx(0.0005, abs=1e-12)
    np.testing.assert_allclose(scene.seam_centre(0.3), 0.0)
    # a least-squares line over +-L differs from it: by the kink's V, L / 2 sin(kink / 2)
    # sideways, and the high-low tilts it by 3 hl / (4 L)
    kinked = PipeScene(kink=scene.kink, kink_angle=0.6)
    stepped = PipeScene(high_low=0.0005)
    for L in (0.03, 0.1):
        p, d = kinked.best_fit_axis(L)
        assert math.degrees(math.acos(abs(d[2]))) < 1e-6
        assert np.linalg.norm(p) == pytest.approx(L / 2 * math.sin(scene.kink / 2), rel=0.05)
        p, d = stepped.best_fit_axis(L)
        assert math.acos(abs(d[2])) == pytest.approx(3 * 0.0005 / (4 * L), rel=0.05)


def test_realistic_preset_is_within_the_issue_ranges():
    w = load_world('realistic')
    sc = w.apply_to_scene(PipeScene())
    assert 0 < sc.ovality <= 0.01 and 0 < sc.high_low <= 0.0005
    assert 0 < sc.kink <= math.radians(0.5)
    g = sc.gap_at(np.linspace(-np.pi, np.pi, 361))
    assert g.min() >= 0.0015 - 1e-12 and g.max() <= 0.0025 + 1e-12 and sc.tacks > 0
    assert w.radiometry.specular_weight > 0 and w.radiometry.reference_distance > 0
    assert w.optics.aperture_m > 0 and w.optics.supersampling > 1
    assert w.radiometry.flicker_depth > 0 and w.radiometry.gamma != 1.0
    assert 1.5e-5 <= w.robot.repeatability <= 3e-5
    assert 3e-4 <= w.robot.absolute_error <= 5e-4
    # the run's radius, gap and pose are kept
    T = np.eye(4)
    T[:3, 3] = (0.6, 0, 0.4)
    mine = w.apply_to_scene(PipeScene(radius=0.0515, gap=0.0021, w_T_pipe=T))
    assert mine.radius == 0.0515 and mine.gap == 0.0021
    np.testing.assert_array_equal(mine.w_T_pipe, T)


def test_world_file_errors(tmp_path):
    from slvs_sim.world import World
    with pytest.raises(ValueError, match='unknown sections'):
        World.from_dict({'lights': {}})
    with pytest.raises(ValueError, match='not world effects'):
        World.from_dict({'scene': {'radius': 0.06}})
    with pytest.raises(ValueError, match='unknown radiometry'):
        World.from_dict({'radiometry': {'shine': 1}})
    with pytest.raises(ValueError, match='ovality'):
        World.from_dict({'scene': {'ovality': 0.2}})
    with pytest.raises(ValueError, match='cannot read world'):
        load_world(str(tmp_path / 'none.yaml'))
    p = tmp_path / 'w.yaml'
    p.write_text('radiometry: {specular_weight: 0.5}\nnoise: null\n')
    w = load_world(str(p))
    assert w.noise is None and w.radiometry.specular_weight == 0.5 and w.name == 'w'
    assert Radiometry(specular_weight=0.5) == w.radiometry
