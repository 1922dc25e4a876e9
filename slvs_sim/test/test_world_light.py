"""Light and camera effects of the world model, each against its physics.

Noise-free renders of a 640 x 512 camera (the default optics binned 4 x 4) unless stated.
"""

import math

import numpy as np
import pytest
from scipy.optimize import brentq
from slvs_phase.calibration import default_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set, dual_frequency, Pattern
from slvs_sim.render import Optics, Radiometry, Renderer
from slvs_sim.scene import PipeScene

S_DESIRED = [0.05, 0.0, 0.45, 0.8, 1.0]
S_UW0 = [0.0, 0.0, 0.45, 0.0, 0.0]


@pytest.fixture(scope='module')
def rig():
    r = default_rig(2)
    r.camera = r.camera.scaled(2)
    return r


def surface_points(rig, g):
    """Camera-frame surface points (N, 3) of the lit pixels and their (V, U)."""
    V, U = np.nonzero(g.lit_mask)
    cam = rig.camera
    X = np.column_stack([(U - cam.cx) / cam.fx, (V - cam.cy) / cam.fy, np.ones(U.size)])
    return X * g.depth[V, U][:, None], V, U


def test_inverse_square_falloff_follows_the_distance(rig):
    T = pose_from_features(S_DESIRED)
    ps = default_pattern_set()
    flat = Renderer(rig, PipeScene(), ps, noise=None).geometry(T)
    fall = Renderer(rig, PipeScene(), ps, noise=None,
                    radiometry=Radiometry(reference_distance=0.45)).geometry(T)
    X, V, U = surface_points(rig, flat)
    c_p = np.linalg.inv(rig.p_T_c)[:3, 3]
    dist = np.linalg.norm(X - c_p, axis=1)
    ratio = fall.shading[V, U] / flat.shading[V, U]
    np.testing.assert_allclose(ratio, (0.45 / dist) ** 2, rtol=1e-6)
    # two depths: the intensity ratio is the inverse square of the distance ratio
    i, j = np.argmin(dist), np.argmax(dist)
    assert dist[j] / dist[i] > 1.5
    assert ratio[i] / ratio[j] == pytest.approx((dist[j] / dist[i]) ** 2, rel=1e-6)


def _mirror_column(rig, scene, D):
    """Column of the mirror point near the centre row.

    For the pipe axis along camera y at camera distance D: independent 2D geometry in the
    plane y = 0.
    """
    cam_c = np.array([0.0, 0.0])
    proj_c = np.linalg.inv(rig.p_T_c)[[0, 2], 3]
    centre = np.array([0.0, D])
    R = scene.radius

    def f(th):
        P = centre + R * np.array([math.sin(th), -math.cos(th)])
        n = (P - centre) / R
        a = (cam_c - P) / np.linalg.norm(cam_c - P)
        b = (proj_c - P) / np.linalg.norm(proj_c - P)
        h = a + b
        return n[0] * h[1] - n[1] * h[0]      # zero when n is parallel to the bisector
    th = brentq(f, -1.0, 1.0, xtol=1e-14)
    P = centre + R * np.array([math.sin(th), -math.cos(th)])
    cam = rig.camera
    return cam.fx * P[0] / P[1] + cam.cx


@pytest.mark.parametrize('alpha', [0.05, 0.1])
def test_specular_highlight_at_the_mirror_direction(rig, alpha):
    T = pose_from_features(S_UW0)
    ps = default_pattern_set()
    diffuse = Renderer(rig, PipeScene(), ps, noise=None).geometry(T)
    shiny = Renderer(rig, PipeScene(), ps, noise=None, radiometry=Radiometry(
        specular_weight=1.0, specular_roughness=alpha)).geometry(T)
    spec = shiny.shading - diffuse.shading
    row = int(rig.camera.cy) + 9        # 9 px below the seam: the out-of-plane tilt of the
    prof = spec[row]                    # bisector there moves the peak by < 0.01 px
    k = int(np.argmax(prof))
    # sub-pixel peak by a parabola through the three samples around the maximum
    y0, y1, y2 = prof[k - 1:k + 2]
    peak = k + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    assert peak == pytest.approx(_mirror_column(rig, PipeScene(), 0.45), abs=0.6)
    # the highlight sits off the generatrix (the column of the axis), between camera and
    # projector, and it is a narrow lobe
    assert peak < rig.camera.cx
    assert (prof > 0.5 * prof.max()).sum() < (8 if alpha == 0.05 else 20)


def test_specular_highlight_saturates_at_high_exposure(rig):
    T = pose_from_features(S_UW0)
    ps = dual_frequency()      # its frame 5 lights the highlight near full (chosen for it)
    p = ps.patterns()[5]
    for gain, expect in ((0.6, False), (1.0, True)):
        r = Renderer(rig, PipeScene(), ps, noise=None, radiometry=Radiometry(
            gain=gain, specular_weight=0.35, specular_roughness=0.3))
        d = Renderer(rig, PipeScene(), ps, noise=None, radiometry=Radiometry(gain=gain))
        g, gd = r.geometry(T), d.geometry(T)
        f = r.frame(g, p)
        sat = (f == 255)
        assert sat.any() == expect
        # the diffuse-only steel does not saturate at either exposure
        assert not (d.frame(gd, p) == 255).any()
        if expect:
            # saturation where the specular lobe is
            spec = g.shading - gd.shading
            assert spec[sat].mean() > 3.0 * spec[g.lit_mask].mean()


def _edge_sigma(profile):
    """Standard deviation (px) of the derivative of a step profile."""
    w = np.abs(np.diff(profile.astype(np.float64)))
    x = np.arange(w.size)
    m = (w * x).sum() / w.sum()
    return math.sqrt(max((w * (x - m) ** 2).sum() / w.sum(), 0.0))


def test_defocus_blur_grows_with_distance_from_focus(rig):
    T = pose_from_features(S_UW0)
    ps = default_pattern_set()
    p = Pattern(0, 0, 912.0, 3, 0)
    row = int(rig.camera.cy) + 40       # away from the groove (the centre rows)
    sigmas, predicted = [], []
    for focus in (0.447, 0.35, 0.30, 0.25, 0.22):
        optics = Optics(aperture_m=0.004, focus_distance_m=focus)
        r = Renderer(rig, PipeScene(), ps, noise=None, optics=optics,
                     radiometry=Radiometry(projector_dn=0.0, ambient_dn=100.0))
        g = r.geometry(T)
        sig = r.signal(g, p)
        # the left silhouette: the pipe against the black background
        left = int(np.flatnonzero(g.pipe_mask[row])[0])
        sigmas.append(_edge_sigma(sig[row, left - 12:left + 12]))
        predicted.append(float(optics.blur_sigma_px(g.depth[row, left], rig.camera.fx)))
    assert predicted[0] < 0.05 and sigmas[0] < 0.3
    assert all(b > a for a, b in zip(sigmas, sigmas[1:]))         # grows with |z - z_f|
    for s, q in zip(sigmas[2:], predicted[2:]):          # sigma >= 0.9 px
        assert s == pytest.approx(q, rel=0.15)


def test_ambient_flicker_at_twice_the_mains_over_a_sequence(rig):
    T = pose_from_features(S_DESIRED)
    ps = default_pattern_set()
    rad = Radiometry(flicker_depth=0.2, mains_hz=50.0, frame_rate=60.0, exposure_time=0.004)
    r = Renderer(rig, PipeScene(), ps, noise=None, radiometry=rad)
    g = r.geometry(T)
    shadow = g.pipe_mask & ~g.lit_mask
    assert shadow.sum() > 100
    n = 60
    p = ps.patterns()[0]
    level = np.array([r.signal(g, p, k / 60.0)[shadow].mean() for k in range(n)])
    k_ambient = level / rad.ambient_dn
    expect = 1.0 + 0.2 * np.sinc(100.0 * 0.004) * np.cos(2 * np.pi * 100.0 * np.arange(n) / 60)
    np.testing.assert_allclose(k_ambient, expect, rtol=1e-5)
    # 100 Hz sampled at 60 Hz: the sequence's mean level oscillates at |100 - 2 x 60| = 20 Hz
    spec = np.abs(np.fft.rfft(level - level.mean()))
    assert int(np.argmax(spec)) * 60.0 / n == pytest.approx(20.0)
    # frames of one capture: frame k at k / frame_rate
    assert r.frame_time(ps.patterns()[7], 1.0) == pytest.approx(1.0 + 7 / 60.0)
    # an exposure of one ripple period averages the flicker away
    flat = Renderer(rig, PipeScene(), ps, noise=None, radiometry=Radiometry(
        flicker_depth=0.2, exposure_time=0.01))
    assert flat.radiometry.ambient_factor(0.123) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize('compensated', [False, True])
def test_projector_gamma_response_curve(rig, compensated):
    T = pose_from_features(S_DESIRED)
    ps = default_pattern_set()
    r = Renderer(rig, PipeScene(), ps, noise=None, radiometry=Radiometry(
        gamma=2.2, gamma_compensation=compensated, ambient_dn=0.0))
    g = r.geometry(T)
    ok = g.lit_mask & (g.shading > 20)
    v, out = [], []
    for p in ps.patterns()[10:20]:
        v.append(ps.intensity(p, g.U_p[ok]))
        out.append(r.signal(g, p)[ok] / g.shading[ok])
    v, out = np.concatenate(v), np.concatenate(out)
    m = v > 0.05
    slope = np.polyfit(np.log(v[m]), np.log(out[m]), 1)[0]
    if compensated:
        assert slope == pytest.approx(1.0, abs=0.01)
        # the 8-bit table leaves steps of the LUT: at most one code step of v ** (1 / 2.2)
        assert np.max(np.abs(out - v)) < 2.2 / 255
    else:
        assert slope == pytest.approx(2.2, abs=0.01)
        np.testing.assert_allclose(out, v ** 2.2, atol=1e-5)


def test_pixel_area_integration_at_the_silhouette(rig):
    """Supersampled rows carry the pipe's true width; centre sampling rounds it."""
    T = pose_from_features(S_UW0)
    ps = default_pattern_set()
    p = Pattern(0, 0, 912.0, 3, 0)
    cam = rig.camera
    width = 2.0 * cam.fx * math.tan(math.asin(0.051 / 0.45))     # silhouettes, px
    rows = slice(20, 60)                         # far from the groove (the image centre)
    errs = {}
    for n in (1, 8):
        r = Renderer(rig, PipeScene(), ps, noise=None, optics=Optics(supersampling=n),
                     radiometry=Radiometry(projector_dn=0.0, ambient_dn=100.0))
        g = r.geometry(T)
        covered = r.signal(g, p)[rows].sum(axis=1) / 100.0
        errs[n] = np.abs(covered - width)
        if n > 1:
            edge = (g.ambient > 0) & (g.ambient < 100.0)
            assert edge[rows].sum(axis=1).min() >= 2          # both silhouettes partial
    assert errs[8].max() < 0.03
    assert errs[1].max() > 0.1


def test_supersampling_mixes_the_phase_at_the_groove_edges(rig):
    T = pose_from_features(S_UW0)
    ps = default_pattern_set()
    r = Renderer(rig, PipeScene(), ps, noise=None, optics=Optics(supersampling=4))
    r1 = Renderer(rig, PipeScene(), ps, noise=None)
    g, g1 = r.geometry(T), r1.geometry(T)
    inner = ~np.pad(np.ones((g.shape[0] - 4, g.shape[1] - 4), bool), 2)
    diff = np.abs(g.shading - g1.shading) > 1e-9
    grooves = np.flatnonzero(g1.groove_mask.any(axis=1))
    # only edge pixels change: at the groove rows' borders and the silhouettes
    changed_rows = np.flatnonzero(diff.any(axis=1) & ~inner.all(axis=1))
    assert changed_rows.size > 0
    assert np.all(np.abs(g.shading - g1.shading)[~diff] == 0)
    assert set(grooves.min() + np.array([-1, 0])) & set(np.flatnonzero(diff.any(axis=1)))
