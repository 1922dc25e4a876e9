"""The sub-pixel seam: the gap's two edges in the modulation map (issue 13).

Fringe sequences rendered by slvs_sim with pixel-area integration (8 x 8 n-rooks sub-rays
at the edge pixels, so that an edge along the rows has 64 coverage levels), read and shot
noise, decoded by slvs_phase.decode and extracted with the decoder's modulation map, at
sub-pixel axial shifts of the pipe over one row pitch (0.28 mm at 0.45 m here). The binary
centroid of the same maps snaps to the rows at u = w = 0 (the old seam, kept as the
detector and fallback): the tests show it worse in the same run, so that they can fail.
Ideal world otherwise (slvs_sim defaults: no specular lobe, no defocus).
"""

import functools

import numpy as np
import pytest

from slvs_phase.calibration import default_rig
from slvs_phase.decode import decode
from slvs_phase.extraction import extract, ExtractionParams
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_phase.seam import SeamParams

sim = pytest.importorskip('slvs_sim.render')
from slvs_sim import ground_truth as gt  # noqa: E402
from slvs_sim.scene import PipeScene  # noqa: E402

RIG = default_rig(2)
PS = default_pattern_set()
SQUARE = (0.05, 0.0, 0.45, 0.0, 0.0)      # u = w = 0, the demo's geometry
DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)     # the paper's desired pose
INITIAL = (0.03, 0.0, 0.5, 0.5, -0.2)     # the paper's initial pose
ROW_PITCH = 0.28e-3


@functools.lru_cache(maxsize=None)
def renderer(supersampling, rooks):
    optics = sim.Optics(supersampling=supersampling, subsample_rooks=rooks)
    return sim.Renderer(RIG, PipeScene(), PS, noise=sim.Noise(), optics=optics)


@functools.lru_cache(maxsize=None)
def decoded(s, dy, supersampling=8, rooks=True, seed=0):
    """(decode result, true features) of the pose s moved by dy (m) along the pipe axis."""
    x, ys, z, u, w = s
    T = pose_from_features((x, ys + dy, z, u, w), 0.0)
    ren = renderer(supersampling, rooks)
    d = decode(ren.frames(ren.geometry(T), np.random.default_rng(seed)), PS)
    return d, gt.features(T)


def seam_errors(s, shifts, width_tol=0.02e-3, **kw):
    """y_s errors (m) of the edge seam and of the binary centroid over the shifts."""
    edges, binary = [], []
    for dy in shifts:
        d, true = decoded(s, float(dy), **kw)
        res = extract(d.up, RIG, modulation=d.modulation)
        assert res.valid, res.reason
        assert res.seam_method == 'edges', res.seam_fallback_reason
        edges.append(res.s[1] - true[1])
        binary.append(res.seam_binary_point[1] - true[1])
        assert res.seam_width == pytest.approx(0.002, abs=width_tol)
    return np.array(edges), np.array(binary)


def test_seam_follows_subpixel_shifts_at_u_w_0():
    """Seam along the rows: edges within 10 um over a row pitch, the binary centroid not."""
    shifts = np.linspace(0.0, ROW_PITCH, 11)
    edges, binary = seam_errors(SQUARE, shifts)
    assert np.ptp(edges) <= 0.01e-3 and np.max(np.abs(edges)) <= 0.01e-3, edges
    # the old estimator on the same maps: a row-pitch sawtooth (+-0.07 mm here)
    assert np.ptp(binary) >= 0.1e-3, binary
    assert np.max(np.abs(binary)) >= 5 * np.max(np.abs(edges))


@pytest.mark.parametrize('s', [DESIRED, INITIAL], ids=['desired', 'initial'])
def test_seam_follows_subpixel_shifts_at_the_papers_poses(s):
    edges, binary = seam_errors(s, np.linspace(0.0, ROW_PITCH, 6))
    assert np.ptp(edges) <= 0.01e-3 and np.max(np.abs(edges)) <= 0.01e-3, edges
    assert np.ptp(edges) <= np.ptp(binary), (edges, binary)


def test_seam_steeper_than_the_rows_profiles_along_the_rows(monkeypatch):
    """At u = 1.15 the seam crosses the image rows more steeply than the columns."""
    import slvs_phase.seam as seam
    seen = []
    edge_seam = seam.edge_seam
    monkeypatch.setattr(seam, 'edge_seam', lambda *a, **k: seen.append(edge_seam(*a, **k))
                        or seen[-1])
    edges, binary = seam_errors((0.0, 0.0, 0.45, 1.15, 0.0), np.linspace(0.0, ROW_PITCH, 4))
    assert seen and not any(e.along_rows for e in seen)
    assert np.max(np.abs(edges)) <= 0.01e-3, edges


def test_square_grid_subsamples_limit_the_seam_not_the_estimator():
    """With the realistic preset's 4 x 4 grid an edge along the rows has 4 levels.

    Maps less than a quarter row apart are then identical near the gap; the edges still
    stay within the demo's 0.05 mm (and well inside the binary centroid's sawtooth).
    """
    shifts = np.linspace(0.0, ROW_PITCH, 6)
    # (each edge's coverage is a multiple of 1/4 px: the width within 2 x 0.035 mm)
    edges, binary = seam_errors(SQUARE, shifts, width_tol=0.075e-3, supersampling=4,
                                rooks=False)
    assert np.max(np.abs(edges)) <= 0.04e-3, edges
    assert np.ptp(edges) < 0.5 * np.ptp(binary), (edges, binary)


def test_edges_and_binary_agree_to_a_pixel_and_backends_agree():
    d, true = decoded(SQUARE, 0.1e-3)
    res = {b: extract(d.up, RIG, ExtractionParams(backend=b), modulation=d.modulation)
           for b in ('numpy', 'numba')}
    assert res['numpy'].seam_method == res['numba'].seam_method == 'edges'
    assert abs(res['numpy'].s[1] - res['numba'].s[1]) < 1e-8
    r = res['numpy']
    assert abs(r.seam_point[1] - r.seam_binary_point[1]) < 1.5 * ROW_PITCH


def test_without_modulation_the_binary_seam_stands():
    d, true = decoded(SQUARE, 0.1e-3)
    plain = extract(d.up, RIG)
    assert plain.valid and plain.seam_method == 'binary' and plain.seam_fallback_reason == ''
    off = extract(d.up, RIG, ExtractionParams(seam=SeamParams(subpixel=False)),
                  modulation=d.modulation)
    assert off.seam_method == 'binary'
    np.testing.assert_array_equal(off.s, plain.s)
    np.testing.assert_array_equal(plain.seam_point, plain.seam_binary_point)


@pytest.mark.parametrize('bad, why', [
    (lambda m: m[:-2], 'shape'),
    (lambda m: m.astype(np.uint8), 'float array'),
    (lambda m: 'modulation', 'float array'),
    (lambda m: np.full_like(m, 50.0), 'gap edges found in 0'),
    (lambda m: np.full_like(m, np.nan), 'both sides'),
    (lambda m: (lambda: None), 'no modulation map'),
], ids=['shape', 'dtype', 'type', 'flat', 'nan', 'callable-none'])
def test_a_modulation_map_that_does_not_fit_falls_back_with_the_reason(bad, why):
    d, true = decoded(SQUARE, 0.1e-3)
    plain = extract(d.up, RIG)
    res = extract(d.up, RIG, modulation=bad(d.modulation))
    assert res.valid and res.seam_method == 'binary', res.reason
    assert why in res.seam_fallback_reason, res.seam_fallback_reason
    np.testing.assert_array_equal(res.s, plain.s)


def test_modulation_given_late_by_a_callable():
    d, true = decoded(SQUARE, 0.1e-3)
    calls = []

    def later():
        calls.append(1)
        return d.modulation
    res = extract(d.up, RIG, modulation=later)
    direct = extract(d.up, RIG, modulation=d.modulation)
    assert calls == [1] and res.seam_method == 'edges'
    assert res.s[1] == direct.s[1]


def test_a_tack_bridging_the_gap_in_some_columns_is_left_out():
    """16 of the band's 108 columns with the gap filled (phase and modulation): no bias.

    (Wider bridges fail the binary detector first: its gap must be 80 % off.)
    """
    d, true = decoded(SQUARE, 0.1e-3)
    ref = extract(d.up, RIG, modulation=d.modulation)
    up, mod = d.up.copy(), d.modulation.copy()
    col = int(round(ref.seam_point[0] / ref.seam_point[2] * RIG.camera.fx + RIG.camera.cx))
    row = int(round(ref.seam_point[1] / ref.seam_point[2] * RIG.camera.fy + RIG.camera.cy))
    cols = slice(col - 16, col)
    rows = slice(row - 6, row + 7)
    mod[rows, cols] = np.median(mod[row - 20:row - 10, cols], axis=0)
    up[rows, cols] = np.nan_to_num(up[row - 12, cols])[None, :]
    res = extract(up, RIG, modulation=mod)
    assert res.seam_method == 'edges', res.seam_fallback_reason
    assert res.seam_points_used <= ref.seam_points_used - 16
    assert abs(res.s[1] - true[1]) <= 0.01e-3, (res.s[1] - true[1])


def test_seam_params_refuse_bad_edge_settings():
    with pytest.raises(ValueError, match='edge_px'):
        SeamParams(edge_px=0)
    with pytest.raises(ValueError, match='min_contrast'):
        SeamParams(min_contrast=0.0)
    with pytest.raises(ValueError, match='min_lines'):
        SeamParams(min_lines=1.5)


@pytest.mark.parametrize('world_name, lo_um, hi_um', [('ideal', 150.0, None),
                                                      ('pixel_area', None, 40.0)])
def test_only_a_pixel_area_world_gives_a_continuous_seam_at_640_x_512(
        world_name, lo_um, hi_um):
    """Pixel centres quantise the seam at the servo tests' resolution; pixel area does not.

    640 x 512 (0.57 mm per row at 0.45 m), a slanted seam (u, w of the integration test's
    teach pose), 1.2 mm of axial shifts in 60 um steps: pixel centres give a staircase
    (measured: errors over a 282 um range, dead zones of ~0.25 mm), the pixel-area world a
    continuous seam (range 8 um). Either side failing means the world no longer shows what
    slvs_sim/config/world_pixel_area.yaml says it is for.
    """
    from slvs_sim.world import load_world
    world = load_world(world_name)
    rig = default_rig(4)
    ren = sim.Renderer(rig, world.apply_to_scene(PipeScene()), PS, noise=world.noise,
                       radiometry=world.radiometry, optics=world.optics)
    x, ys, z, u, w = (0.0533, 0.0019, 0.4479, -0.0095, -0.0013)
    errors = []
    for dy in np.arange(-0.6e-3, 0.6e-3 + 1e-9, 0.06e-3):
        T = pose_from_features((x, ys + dy, z, u, w), 0.0)
        d = decode(ren.frames(ren.geometry(T), np.random.default_rng(5)), PS)
        res = extract(d.up, rig, modulation=d.modulation)
        assert res.valid, res.reason
        assert res.seam_method == 'edges', res.seam_fallback_reason
        errors.append(res.s[1] - gt.features(T)[1])
    spread_um = 1e6 * float(np.ptp(errors))
    if lo_um is not None:
        assert spread_um > lo_um, f'{world_name}: y_s errors over {spread_um:.1f} um'
    if hi_um is not None:
        assert spread_um < hi_um, f'{world_name}: y_s errors over {spread_um:.1f} um'
