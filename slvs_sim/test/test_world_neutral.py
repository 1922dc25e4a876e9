"""Every world effect off reproduces the renderer of before the world model, bit for bit.

`world_reference_render.py` beside this file is a frozen copy of slvs_sim.render as it was
before issue 13; the ideal preset and every knob at its neutral value must render the same
images (same geometry maps, same noisy frames for the same seed).
"""

import dataclasses

import numpy as np
import pytest
from slvs_phase.calibration import default_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_sim.render import Noise, Optics, Radiometry, Renderer
from slvs_sim.scene import EFFECT_KEYS, PipeScene
from slvs_sim.world import load_world, World
import world_reference_render as ref

S_DESIRED = [0.05, 0.0, 0.45, 0.8, 1.0]
S_INITIAL = [0.03, 0.0, 0.5, 0.5, -0.2]
S_UW0 = [0.0, 0.0, 0.45, 0.0, 0.0]


@pytest.fixture(scope='module')
def rig():
    r = default_rig(2)
    r.camera = r.camera.scaled(2)          # 640 x 512: fast, same optics
    return r


def _images(renderer, T, seed=3, frames=(0, 7, 13)):
    g = renderer.geometry(T)
    ps = renderer.pattern_set.patterns()
    rng = np.random.default_rng(seed)
    return g, [renderer.frame(g, ps[k], rng) for k in frames]


def _same(a, b):
    ga, fa = a
    gb, fb = b
    for name in ('U_p', 'V_p', 'depth', 'z_pipe', 'shading', 'ambient'):
        np.testing.assert_array_equal(getattr(ga, name), getattr(gb, name), err_msg=name)
    for name in ('pipe_mask', 'lit_mask', 'groove_mask'):
        np.testing.assert_array_equal(getattr(ga, name), getattr(gb, name), err_msg=name)
    for x, y in zip(fa, fb):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize('s, roll', [(S_DESIRED, 0.0), (S_INITIAL, 1.3), (S_UW0, 0.2)])
def test_ideal_preset_is_todays_renderer(rig, s, roll):
    w = load_world('ideal')
    assert w.effects() == [] and w.robot.exact
    ps = default_pattern_set()
    T = pose_from_features(s, roll)
    new = Renderer(rig, w.apply_to_scene(PipeScene()), ps, noise=w.noise,
                   radiometry=w.radiometry, optics=w.optics)
    old = ref.Renderer(rig, PipeScene(), ps, noise=ref.Noise(), radiometry=ref.Radiometry())
    _same(_images(new, T), _images(old, T))


NEUTRAL_RADIOMETRY = {
    'specular_weight': 0.0, 'specular_roughness': 0.05, 'fresnel_f0': 0.9,
    'flicker_depth': 0.0, 'mains_hz': 60.0, 'flicker_phase': 1.0, 'frame_rate': 30.0,
    'exposure_time': 0.004, 'gamma_compensation': True, 'compensation_bits': 10,
    'reference_distance': 0.0, 'gamma': 1.0}
NEUTRAL_SCENE = {
    'ovality': 0.0, 'ovality_angle': 0.3, 'ovality_angle_b': 1.1, 'high_low': 0.0,
    'high_low_angle': 0.5, 'kink': 0.0, 'kink_angle': 0.2, 'gap_variation': 0.0,
    'gap_angle': 2.0, 'tacks': 0, 'tack_angle': 0.5, 'tack_length': 0.01,
    'tack_height': 0.002, 'tack_overlap': 0.002, 'albedo_variation': 0.0,
    'albedo_length': 0.02, 'albedo_seed': 9, 'ink_marks': 0, 'ink_albedo': 0.1,
    'ink_width': 0.01}
NEUTRAL_OPTICS = {'aperture_m': 0.0, 'focus_distance_m': 0.3, 'focal_length_m': 0.025,
                  'supersampling': 1, 'subsample_rooks': True}


def test_every_scene_effect_key_has_a_neutral_case():
    assert set(NEUTRAL_SCENE) == set(EFFECT_KEYS)
    extra = {f.name for f in dataclasses.fields(Radiometry)} - {
        f.name for f in dataclasses.fields(ref.Radiometry)}
    assert extra <= set(NEUTRAL_RADIOMETRY)
    assert {f.name for f in dataclasses.fields(Optics)} == set(NEUTRAL_OPTICS)


@pytest.mark.parametrize('section, key', [('radiometry', k) for k in NEUTRAL_RADIOMETRY]
                         + [('scene', k) for k in NEUTRAL_SCENE]
                         + [('optics', k) for k in NEUTRAL_OPTICS])
def test_each_knob_at_its_neutral_value_is_todays_renderer(rig, section, key):
    ps = default_pattern_set()
    T = pose_from_features(S_DESIRED, 0.4)
    table = {'radiometry': NEUTRAL_RADIOMETRY, 'scene': NEUTRAL_SCENE,
             'optics': NEUTRAL_OPTICS}[section]
    w = World.from_dict({section: {key: table[key]}})
    new = Renderer(rig, w.apply_to_scene(PipeScene()), ps, noise=w.noise,
                   radiometry=w.radiometry, optics=w.optics)
    old = ref.Renderer(rig, PipeScene(), ps, noise=ref.Noise(), radiometry=ref.Radiometry())
    _same(_images(new, T, frames=(2, 15)), _images(old, T, frames=(2, 15)))


def test_todays_radiometry_knobs_unchanged(rig):
    """The knobs that existed before (fall-off, gamma, gain, 12 bit) render as before."""
    ps = default_pattern_set()
    T = pose_from_features(S_INITIAL)
    kw = {'reference_distance': 0.5, 'gamma': 1.8, 'gain': 1.3, 'bit_depth': 12,
          'projector_bits': 8, 'pixelated_projector': True, 'black_level_dn': 3.0}
    new = Renderer(rig, PipeScene(roughness=1e-5), ps, noise=Noise(3.0, 20.0),
                   radiometry=Radiometry(**kw))
    old = ref.Renderer(rig, PipeScene(roughness=1e-5), ps, noise=ref.Noise(3.0, 20.0),
                       radiometry=ref.Radiometry(**kw))
    _same(_images(new, T), _images(old, T))
