"""The simulated camera's exposure: light x exposure / nominal, before noise and saturation.

sim_camera renders a PatternRequest with exposure_time e as `Renderer.frame(...,
light_scale=e / nominal)`; this is that factor against the renderer's own signal.
"""

import numpy as np
import pytest
from slvs_phase.calibration import default_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set
from slvs_sim.render import Noise, Radiometry, Renderer
from slvs_sim.scene import PipeScene


@pytest.fixture(scope='module')
def scene():
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)          # 320 x 256
    ps = default_pattern_set()
    ren = Renderer(rig, PipeScene(), ps, noise=None, radiometry=Radiometry(ambient_dn=15.0))
    return ren, ren.geometry(pose_from_features([0.05, 0.0, 0.45, 0.0, 0.0])), ps


def test_light_scales_with_the_exposure_then_saturates(scene):
    ren, g, ps = scene
    p = ps.patterns()[3]
    sig = ren.signal(g, p)
    one = ren.frame(g, p)
    assert np.array_equal(ren.frame(g, p, light_scale=1.0), one)   # nominal: as before
    for k in (0.25, 2.0, 5.0):
        img = ren.frame(g, p, light_scale=k).astype(np.float64)
        want = np.clip(np.floor(sig.astype(np.float64) * k + 0.5), 0, 255)
        assert np.max(np.abs(img - want)) <= 1.0                     # float32 rounding
    hot = ren.frame(g, p, light_scale=5.0)
    assert (hot == 255).mean() > (one == 255).mean()                 # saturation grows
    with pytest.raises(ValueError, match='light_scale'):
        ren.frame(g, p, light_scale=-1.0)


def test_shot_noise_follows_the_scaled_light(scene):
    ren0, g, ps = scene
    ren = Renderer(ren0.rig, PipeScene(), ps, noise=Noise(read_noise_dn=0.0),
                   radiometry=ren0.radiometry)
    p = ps.patterns()[0]
    sig = ren.signal(g, p)
    sel = (sig > 20) & (sig < 50)
    for k in (1.0, 4.0):
        d = np.stack([ren.frame(g, p, np.random.default_rng(i), light_scale=k)
                      for i in range(2)]).astype(np.float64)
        var = np.var(d[0][sel] - d[1][sel]) / 2
        # shot variance = gain * S * shot_factor (DN^2) of the scaled signal S
        expect = float(np.mean(sig[sel])) * k * ren.radiometry.gain * ren.noise.shot_factor
        assert var == pytest.approx(expect, rel=0.15)
