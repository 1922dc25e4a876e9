"""The renderer against independent per-pixel geometry, the decoder and its noise model."""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.optimize import brentq
from slvs_phase.calibration import default_rig, Rig
from slvs_phase.features import pose_from_features
from slvs_phase.geometry import make_pose
from slvs_phase.patterns import default_pattern_set, dual_frequency
from slvs_sim.render import Noise, Radiometry, Renderer
from slvs_sim.scene import load_scene, PipeScene

S_DESIRED = np.array([0.05, 0.0, 0.45, 0.8, 1.0])
S_INITIAL = np.array([0.03, 0.0, 0.5, 0.5, -0.2])


@pytest.fixture(scope='module')
def small_rig():
    """The default rig binned 4 x 4 (640 x 512): same optics, fast tests."""
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(2)
    return rig


def pixel_truth(rig, scene, c_T_pipe, U, V):
    """Independent per-pixel reference: root-find the ray's distance to the axis.

    Returns (U_p, V_p, lit) or None when the ray misses the pipe surface.
    """
    cam = rig.camera
    ray = np.array([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, 1.0])
    P, a = c_T_pipe[:3, 3], c_T_pipe[:3, 2]

    def radial(t):
        X = np.multiply.outer(t, ray) - P
        return np.linalg.norm(X - np.multiply.outer(X @ a, a), axis=-1) - scene.radius

    ts = np.linspace(1e-3, 2.0, 4001)
    f = radial(ts)
    inside = np.flatnonzero(f < 0)
    if inside.size == 0:
        return None
    t = brentq(radial, ts[inside[0] - 1], ts[inside[0]], xtol=1e-14)
    X = t * ray
    z = np.dot(X - P, a)
    if abs(z) < scene.gap / 2 or abs(z) > scene.gap / 2 + scene.length:
        return None
    n = X - P - z * a
    n /= np.linalg.norm(n)
    c_p = np.linalg.inv(rig.p_T_c)[:3, 3]
    faces = np.dot(n, c_p - X) > 0
    uvw = rig.projector.K @ (rig.p_T_c[:3, :3] @ X + rig.p_T_c[:3, 3])
    Up, Vp = uvw[0] / uvw[2], uvw[1] / uvw[2]
    inside_proj = -0.5 <= Up <= rig.projector.width - 0.5 \
        and -0.5 <= Vp <= rig.projector.height - 0.5
    return Up, Vp, bool(faces and inside_proj)


@pytest.mark.parametrize('s, roll', [(S_DESIRED, 0.0), (S_INITIAL, 1.3)])
def test_true_projector_column_matches_per_pixel_root_finding(small_rig, s, roll):
    scene = PipeScene()
    r = Renderer(small_rig, scene, default_pattern_set(), noise=None)
    T = pose_from_features(s, roll)
    g = r.geometry(T)
    rng = np.random.default_rng(5)
    H, W = g.shape
    checked = {'lit': 0, 'unlit': 0, 'miss': 0}
    for _ in range(300):
        V, U = int(rng.integers(H)), int(rng.integers(W))
        ref = pixel_truth(small_rig, scene, T, U, V)
        if ref is None:
            assert not g.pipe_mask[V, U]
            checked['miss'] += 1
            continue
        assert g.pipe_mask[V, U]
        Up, Vp, lit = ref
        assert g.lit_mask[V, U] == lit
        if lit:
            assert g.U_p[V, U] == pytest.approx(Up, abs=1e-6)
            assert g.V_p[V, U] == pytest.approx(Vp, abs=1e-6)
            checked['lit'] += 1
        else:
            assert np.isnan(g.U_p[V, U]) and g.shading[V, U] == 0.0
            checked['unlit'] += 1
    assert checked['lit'] > 30 and checked['miss'] > 30


def _reference_decode(frames, pattern_set):
    """A minimal decoder written from DESIGN.md (atan2 + dual-frequency unwrapping)."""
    out, k = [], 0
    for gr in pattern_set.groups:
        n = np.arange(gr.steps)[:, None, None]
        stack = frames[k:k + gr.steps].astype(np.float64)
        k += gr.steps
        S = (stack * np.sin(2 * np.pi * n / gr.steps)).sum(0)
        C = (stack * np.cos(2 * np.pi * n / gr.steps)).sum(0)
        out.append(np.mod(np.arctan2(S, C), 2 * np.pi))
    (g0, g1), (phi_u, phi_h) = pattern_set.groups, out
    # unit-period phase 0 .. 2 pi covers columns -0.5 .. width - 0.5
    U = np.mod(phi_u / (2 * np.pi) * g0.period_px + 0.5, g0.period_px) - 0.5
    order = np.round(U / g1.period_px - phi_h / (2 * np.pi))
    return (order + phi_h / (2 * np.pi)) * g1.period_px


@pytest.mark.parametrize('s', [S_DESIRED, S_INITIAL])
def test_decoded_phase_matches_true_column(small_rig, s):
    ps = dual_frequency()          # _reference_decode is a two-group decoder
    r = Renderer(small_rig, PipeScene(), ps)
    g, frames = r.render(pose_from_features(s), np.random.default_rng(6))
    # well-lit pixels away from the silhouette and from the projector's last columns, where
    # the unit-period phase wraps (its noise there is the decoder's business, not ours)
    ok = g.lit_mask & (g.shading > 40.0) & (g.U_p < ps.width - 40)
    err = _reference_decode(frames, ps)[ok] - g.U_p[ok]
    assert np.sqrt(np.mean(err ** 2)) < 0.3          # px: 2 DN noise, B >= 20 DN
    assert np.max(np.abs(err)) < 3.0


def test_decoded_phase_by_slvs_phase_decoder(small_rig):
    decode = pytest.importorskip('slvs_phase.decode')
    ps = default_pattern_set()
    r = Renderer(small_rig, PipeScene(), ps)
    g, frames = r.render(pose_from_features(S_DESIRED), np.random.default_rng(7))
    res = decode.decode(frames, ps)
    good = g.lit_mask & (g.shading > 40.0) & (g.U_p < ps.width - 40)
    ok = res.valid & good
    assert ok.sum() > 0.9 * good.sum()
    err = res.up[ok].astype(np.float64) - g.U_p[ok]
    assert np.sqrt(np.mean(err ** 2)) < 0.3
    # the decoder marks nothing valid where the renderer says no light
    assert not np.any(res.valid & ~g.lit_mask & ~g.pipe_mask)


def test_noise_free_frames_follow_the_pattern_formula(small_rig):
    ps = dual_frequency(steps=4, fringes=8)
    r = Renderer(small_rig, PipeScene(), ps, noise=None)
    g, frames = r.render(pose_from_features(S_DESIRED))
    lit = g.lit_mask
    for p in ps.patterns():
        expect = g.ambient + g.shading * ps.intensity(p, np.nan_to_num(g.U_p))
        np.testing.assert_array_less(np.abs(frames[p.index] - expect)[lit], 0.5 + 1e-4)
        np.testing.assert_array_equal(frames[p.index], r.frame(g, p))
    # behind the pipe: no light; shadowed pipe: ambient only, no fringe
    assert np.all(frames[:, ~g.pipe_mask] == 0)
    shadow = g.pipe_mask & ~lit
    assert shadow.any()
    assert np.all(frames[:, shadow] == frames[0, shadow])
    assert np.all(frames[0, shadow] == round(Radiometry().ambient_dn))


@pytest.mark.parametrize('s', [S_DESIRED, S_INITIAL])
def test_paper_poses_show_the_pipe_and_the_seam(s):
    rig = default_rig(2)
    ps = default_pattern_set()
    r = Renderer(rig, PipeScene(), ps)
    g, frames = r.render(pose_from_features(s), np.random.default_rng(8))
    assert g.lit_mask.mean() > 0.1
    # the groove crosses the image and lit pipe lies on both sides of it
    rows = np.flatnonzero(g.groove_mask.any(axis=1))
    cols = np.flatnonzero(g.groove_mask.any(axis=0))
    assert g.groove_mask.sum() > 500 and (np.ptp(cols) > 100 or np.ptp(rows) > 100)
    assert (g.lit_mask & (g.z_pipe > 0)).sum() > 1e4 and (g.lit_mask & (g.z_pipe < 0)).sum() > 1e4
    assert not np.any(g.lit_mask & g.groove_mask)
    # realistic levels: no saturation on the pipe, modulation up to ~80 DN, ambient 15 DN
    assert frames[:, g.pipe_mask].max() < 255
    assert 60.0 < 0.5 * g.shading.max() <= 80.0      # 80 DN at normal incidence
    seam_ring = g.groove_mask
    assert frames[:, seam_ring].mean() < 5.0


def test_shot_and_read_noise_statistics(small_rig):
    ps = default_pattern_set()
    noise = Noise(read_noise_dn=2.0, electrons_per_dn=40.0)
    r = Renderer(small_rig, PipeScene(), ps, noise=noise,
                 radiometry=Radiometry(bit_depth=12))
    g = r.geometry(pose_from_features(S_DESIRED))
    p = ps.patterns()[13]
    sig = r.signal(g, p).astype(np.float64)
    a = r.frame(g, p, np.random.default_rng(9)).astype(np.float64) / (4095 / 255)
    b = r.frame(g, p, np.random.default_rng(10)).astype(np.float64) / (4095 / 255)
    for lo, hi in ((14.9, 15.1), (60.0, 100.0), (140.0, 180.0)):
        m = (sig >= lo) & (sig < hi)
        assert m.sum() > 500
        var = 0.5 * np.var((a - b)[m])
        expect = 4.0 + np.mean(sig[m]) / 40.0 + 1.0 / 12 / (4095 / 255) ** 2
        assert var == pytest.approx(expect, rel=0.15)
        assert np.mean(a[m] - sig[m]) == pytest.approx(0.0, abs=4 * np.sqrt(expect / m.sum()))


def test_bit_depth_gain_and_saturation(small_rig):
    ps = default_pattern_set()
    T = pose_from_features(S_DESIRED)
    r8 = Renderer(small_rig, PipeScene(), ps, noise=None)
    r12 = Renderer(small_rig, PipeScene(), ps, noise=None, radiometry=Radiometry(bit_depth=12))
    p = ps.patterns()[5]  # phase shift pi: bright in the projector's middle, on the pipe
    f8 = r8.frame(r8.geometry(T), p)
    f12 = r12.frame(r12.geometry(T), p)
    assert f8.dtype == np.uint8 and f12.dtype == np.uint16 and f12.max() <= 4095
    np.testing.assert_allclose(f12 / (4095 / 255), f8, atol=0.6)
    hot = Renderer(small_rig, PipeScene(), ps, noise=None, radiometry=Radiometry(gain=4.0))
    fh = hot.frame(hot.geometry(T), p)
    assert fh.max() == 255 and (fh == 255).sum() > 1000


def test_camera_and_projector_distortion_match_opencv():
    rig = default_rig(2)
    rig.camera = dataclasses.replace(rig.camera, dist=np.array([-0.08, 0.05, 1e-3, -5e-4, 0]))
    rig.camera = rig.camera.scaled(2)
    rig.projector = dataclasses.replace(rig.projector, dist=np.array([0.05, -0.02, 0, 0, 0]))
    r = Renderer(rig, PipeScene(), default_pattern_set(), noise=None)
    T = pose_from_features(S_DESIRED)
    g = r.geometry(T)
    V, U = np.nonzero(g.lit_mask)
    pick = np.random.default_rng(11).choice(U.size, 200, replace=False)
    U, V = U[pick], V[pick]
    # recover the surface points from depth and the undistorted rays (via OpenCV)
    pts = cv2.undistortPoints(np.stack([U, V], 1).astype(np.float64)[:, None],
                              rig.camera.K, rig.camera.dist,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                        100, 1e-12))[:, 0]
    X = np.column_stack([pts, np.ones(len(U))]) * g.depth[V, U][:, None]
    # the points lie on the cylinder
    P, a = T[:3, 3], T[:3, 2]
    rel = X - P
    rho = np.linalg.norm(rel - (rel @ a)[:, None] * a, axis=1)
    np.testing.assert_allclose(rho, 0.051, atol=1e-7)
    # and project to the projector where the renderer says
    R, t = rig.p_T_c[:3, :3], rig.p_T_c[:3, 3]
    uv, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, rig.projector.K, rig.projector.dist)
    np.testing.assert_allclose(uv[:, 0, 0], g.U_p[V, U], atol=1e-3)
    np.testing.assert_allclose(uv[:, 0, 1], g.V_p[V, U], atol=1e-3)


def test_rotated_projector_pose(small_rig):
    rig = Rig(small_rig.camera, small_rig.projector,
              make_pose(cv2.Rodrigues(np.array([0.0, -0.15, 0.02]))[0], (0.1, 0.01, 0.02)))
    scene = PipeScene()
    r = Renderer(rig, scene, default_pattern_set(), noise=None)
    T = pose_from_features(S_DESIRED, 0.2)
    g = r.geometry(T)
    assert g.lit_mask.mean() > 0.05
    V, U = np.nonzero(g.lit_mask)
    for i in np.random.default_rng(12).choice(U.size, 20, replace=False):
        Up, Vp, lit = pixel_truth(rig, scene, T, U[i], V[i])
        assert lit and g.U_p[V[i], U[i]] == pytest.approx(Up, abs=1e-6)


def test_roughness_moves_points_to_the_rough_surface(small_rig):
    smooth = PipeScene()
    rough = PipeScene(roughness=20e-6, roughness_length=0.003, roughness_seed=3)
    T = pose_from_features(S_DESIRED)
    gs = Renderer(small_rig, smooth, default_pattern_set()).geometry(T)
    gr = Renderer(small_rig, rough, default_pattern_set()).geometry(T)
    V, U = np.nonzero(gr.lit_mask & gs.lit_mask)
    cam = small_rig.camera
    X = np.column_stack([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, np.ones(U.size)])
    X *= gr.depth[V, U][:, None]
    rel = X - T[:3, 3]
    zp = rel @ T[:3, 2]
    radial = rel - zp[:, None] * T[:3, 2]
    theta = np.arctan2(radial @ T[:3, 1], radial @ T[:3, 0])
    h, _, _ = rough.surface_deviation(theta, zp)
    dev = np.linalg.norm(radial, axis=1) - smooth.radius
    assert np.std(h) == pytest.approx(20e-6, rel=0.5)
    assert np.sqrt(np.mean((dev - h) ** 2)) < 0.05 * np.std(h)   # first-order model
    du = gr.U_p[V, U] - gs.U_p[V, U]
    assert 0.0 < np.sqrt(np.mean(du ** 2)) < 0.5


def test_bad_input_is_refused(small_rig):
    with pytest.raises(TypeError, match='Rig'):
        Renderer('rig', PipeScene(), default_pattern_set())
    with pytest.raises(ValueError, match='columns'):
        Renderer(small_rig, PipeScene(), dual_frequency(width=800))
    r = Renderer(small_rig, PipeScene(), default_pattern_set())
    with pytest.raises(ValueError, match='inside the pipe'):
        r.geometry(make_pose(None, (0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match='positive'):
        PipeScene(radius=-1.0)
    with pytest.raises(ValueError, match='bit_depth'):
        Radiometry(bit_depth=10)


def test_scene_file_round_trip(tmp_path):
    sc = PipeScene(radius=0.06, gap=0.003, roughness=1e-5,
                   w_T_pipe=make_pose(cv2.Rodrigues(np.array([0.1, 0.2, 0.3]))[0], (1, 2, 3)))
    import yaml
    p = tmp_path / 'scene.yaml'
    p.write_text(yaml.safe_dump(sc.to_dict()))
    back = load_scene(p)
    assert back.radius == 0.06 and back.gap == 0.003 and back.roughness == 1e-5
    np.testing.assert_allclose(back.w_T_pipe, sc.w_T_pipe, atol=1e-12)
    p.write_text('radius: 0.05\nbogus: 1\n')
    with pytest.raises(ValueError, match='unknown keys'):
        load_scene(p)


def test_table_normals_are_standard_normal():
    from scipy import stats
    from slvs_sim.render import standard_normal
    z = standard_normal(np.random.default_rng(13), (200, 1000)).ravel().astype(np.float64)
    assert stats.kstest(z, 'norm').pvalue > 1e-3
    assert np.mean(z) == pytest.approx(0.0, abs=0.01)
    assert np.std(z) == pytest.approx(1.0, abs=0.01)
    a = standard_normal(np.random.default_rng(14), (1000,))
    np.testing.assert_array_equal(a, standard_normal(np.random.default_rng(14), (1000,)))


def test_render_preview_writes_a_png(tmp_path, small_rig):
    from slvs_phase.calibration import save_rig
    from slvs_sim import preview
    save_rig(small_rig, tmp_path / 'rig.yaml')
    out = tmp_path / 'sub' / 'preview.png'
    assert preview.main([str(out), '--rig', str(tmp_path / 'rig.yaml'), '--pose', 'initial',
                         '--frame', '3']) == 0
    img = cv2.imread(str(out))
    assert img.shape == (512, 1280, 3) and img.max() == 255
    assert preview.main([str(out), '--frame', '99', '--rig', str(tmp_path / 'rig.yaml')]) == 2


def test_any_pattern_set_renders_in_its_order(small_rig):
    from slvs_phase.patterns import triple_frequency
    ps = triple_frequency()
    r = Renderer(small_rig, PipeScene(), ps, noise=None)
    g, frames = r.render(pose_from_features(S_INITIAL))
    assert frames.shape == (ps.count,) + g.shape and frames.dtype == np.uint8
    lit = g.lit_mask
    for p in ps.patterns():
        expect = g.ambient + g.shading * ps.intensity(p, np.nan_to_num(g.U_p))
        assert np.max(np.abs(frames[p.index] - expect)[lit]) <= 0.5 + 1e-4
