"""GenICam backend against the simulator producer shipped by the genicam wheel (viky.cti)."""

import os

import numpy as np
import pytest

from slvs_phase.acquisition.base import DeviceError, FrameTimeout
from slvs_phase.acquisition.genicam_backend import (
    GenICamCamera, producers_from_environment, simulator_cti_path)
from slvs_phase.acquisition.sequencer import AbortReason, Sequencer, SequencerConfig
from slvs_phase.acquisition.sim_backend import SimRig
from slvs_phase.patterns import dual_frequency

CTI = simulator_cti_path()
pytestmark = pytest.mark.skipif(CTI is None, reason='the genicam wheel has no viky.cti')


@pytest.fixture
def camera():
    cam = GenICamCamera(CTI, device='0', pixel_format='Mono8')
    cam.open()
    yield cam
    cam.close()


def test_simulator_producer_is_found_next_to_the_genicam_package():
    import genicam
    assert CTI == os.path.join(os.path.dirname(genicam.__file__), 'viky.cti')


def test_captures_a_sequence_from_the_simulator(camera):
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    rig = SimRig(lambda *a: None, lambda: 0)  # stands in for a projector that shows nothing
    rig.open(pset)
    seq = Sequencer(rig, camera, pset, SequencerConfig(frame_timeout_s=2.0, max_retries=1,
                                                       frame_shape=(400, 400)))
    res = seq.run(1)
    assert res.success, res.message
    for f in res.frames:
        assert f.frame.image.shape == (400, 400) and f.frame.image.dtype == np.uint8
        assert f.frame.clock == 'host'  # viky has no timestamps
    stamps = [f.frame.stamp_ns for f in res.frames]
    assert stamps == sorted(stamps)


def test_timeout_fires_when_frames_stop(camera):
    camera.trigger()
    assert camera.grab(2.0).image.shape == (400, 400)
    camera.node_map.AcquisitionStop.execute()  # the camera stops delivering
    camera.trigger()
    with pytest.raises(FrameTimeout, match=r'no frame from camera .* within 0\.2 s'):
        camera.grab(0.2)
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    rig = SimRig(lambda *a: None, lambda: 0)
    rig.open(pset)
    res = Sequencer(rig, camera, pset,
                    SequencerConfig(frame_timeout_s=0.1, max_retries=1)).run(2)
    assert res.reason is AbortReason.TIMEOUT and 'frame 1 of 6' in res.message
    camera.node_map.AcquisitionStart.execute()  # and recovers when frames come back
    camera.trigger()
    assert camera.grab(2.0).image.shape == (400, 400)


def test_wrong_frame_size_is_reported(camera):
    pset = dual_frequency(steps=3, fringes=4, width=16, height=4)
    rig = SimRig(lambda *a: None, lambda: 0)
    rig.open(pset)
    res = Sequencer(rig, camera, pset, SequencerConfig(
        frame_timeout_s=1.0, max_retries=0, frame_shape=(2048, 2560))).run(1)
    assert res.reason is AbortReason.BAD_FRAME
    assert '400 x 400 px, expected 2560 x 2048 px' in res.message


@pytest.mark.parametrize('kwargs, match', [
    ({'device': 'nope'}, r"no camera 'nope'; found: Viky serial 0"),
    ({'trigger_mode': 'software'}, 'has no TriggerMode feature'),
    ({'pixel_format': 'Mono12'}, r'refused PixelFormat = .Mono12.; it accepts RGBa8, Mono8'),
    ({'features': ['NoSuchThing=1']}, 'has no GenICam feature NoSuchThing'),
    ({'cti_path': '/nonexistent/x.cti'}, 'does not exist'),
])
def test_bad_configuration_gives_clear_device_errors(kwargs, match):
    cam = GenICamCamera(**{'cti_path': CTI, **kwargs})
    with pytest.raises(DeviceError, match=match):
        cam.open()
    cam.close()


def test_features_and_argument_checks(monkeypatch):
    cam = GenICamCamera(CTI, device='1', features=['AcquisitionFrameRate=50'])
    cam.open()
    try:
        assert cam.node_map.AcquisitionFrameRate.value == 50.0
    finally:
        cam.close()
    with pytest.raises(ValueError, match='Name=value'):
        GenICamCamera(CTI, features=['Gain'])
    with pytest.raises(ValueError, match='trigger_mode'):
        GenICamCamera(CTI, trigger_mode='sometimes')
    monkeypatch.setenv('GENICAM_GENTL64_PATH', os.path.dirname(CTI))
    assert CTI in producers_from_environment()
    monkeypatch.setenv('GENICAM_GENTL64_PATH', '')
    with pytest.raises(DeviceError, match='no GenTL producer'):
        GenICamCamera().open()


def test_device_timestamps_are_carried_and_aligned_to_the_host_clock():
    image = np.zeros((2, 2), np.uint8)
    cam = GenICamCamera(CTI, timestamps='aligned')
    # device clock starts at 5 s; host receives each frame 3 ms, then 1 ms, then 2 ms late
    host0 = 1_700_000_000_000_000_000
    arrivals = [(5_000_000_000, host0 - 5_000_000_000 + 5_000_000_000 + 3_000_000),
                (5_100_000_000, host0 + 100_000_000 + 1_000_000),
                (5_200_000_000, host0 + 200_000_000 + 2_000_000)]
    stamps = [cam._frame(image, c, h) for c, h in arrivals]
    assert all(f.clock == 'camera' for f in stamps)
    # device intervals preserved exactly; the offset follows the least delayed frame
    assert stamps[1].stamp_ns - stamps[0].stamp_ns == 100_000_000 - 2_000_000
    assert stamps[2].stamp_ns == host0 + 200_000_000 + 1_000_000
    raw = GenICamCamera(CTI, timestamps='camera')._frame(image, 5_000_000_000, host0)
    assert raw.stamp_ns == 5_000_000_000 and raw.clock == 'camera'
    none = cam._frame(image, 0, host0)
    assert none.stamp_ns == host0 and none.clock == 'host'


def test_set_exposure_names_the_missing_feature_or_sets_it(camera):
    # the exposure control's actuator: ExposureTime (us) between sequences
    nm = camera.node_map
    if nm.has_node('ExposureTime') or nm.has_node('ExposureTimeAbs'):
        camera.set_exposure(0.004)
        name = 'ExposureTime' if nm.has_node('ExposureTime') else 'ExposureTimeAbs'
        assert nm.get_node(name).value == pytest.approx(4000.0, rel=0.01)
    else:  # viky.cti has none: a DeviceError naming it, which fails the capture cleanly
        with pytest.raises(DeviceError, match='has no GenICam feature ExposureTimeAbs'):
            camera.set_exposure(0.004)
    camera.close()
    with pytest.raises(DeviceError, match='not open'):
        camera.set_exposure(0.004)
