"""trigger_driver at process level: sim end to end, files replay, clean exits.

End to end: trigger_driver -> sim_camera -> the phase decoder core gives the simulator's
true U_p map.
"""

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe, wait_until
from slvs_msgs.msg import FringeFrame
from slvs_msgs.srv import Capture

from slvs_phase.acquisition.base import Frame
from slvs_phase.acquisition.files_backend import write_recording
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.features import pose_from_features
from slvs_phase.patterns import default_pattern_set, dual_frequency, from_metadata
from slvs_phase.ros.conversions import image_fields_to_array as image_to_array

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
S0 = [0.03, 0.0, 0.5, 0.5, -0.2]
ROLL = 0.2


def frame_image(msg):
    i = msg.image
    return image_to_array(i.height, i.width, i.encoding, i.is_bigendian, i.step, i.data)


def sequence(probe, sequence_id, count, timeout=20.0):
    probe.wait_for(lambda m: m.sequence_id == sequence_id and m.index == count - 1,
                   timeout=timeout, what=f'the last frame of sequence {sequence_id}')
    frames = [m for m in probe.messages if m.sequence_id == sequence_id]
    assert [m.index for m in frames] == list(range(count))
    return frames


@pytest.mark.process
def test_sim_end_to_end_gives_the_true_phase_map(tmp_path):
    from slvs_phase.decode import decode
    from slvs_sim.render import Renderer
    from slvs_sim.scene import PipeScene

    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)  # 320 x 256: fast to render and send
    rig_file = str(tmp_path / 'rig.yaml')
    save_rig(rig, rig_file)
    ps = default_pattern_set()
    driver_params = {'backend': 'sim', 'timing.frame_timeout': 5.0, 'timing.max_retries': 1,
                     'camera.width': rig.camera.width, 'camera.height': rig.camera.height}
    with NodeProcess('slvs_phase', 'trigger_driver', params=driver_params) as driver, \
            RosPeer() as peer:
        probe = TopicProbe(FringeFrame, 'fringe/frames', RELIABLE, peer=peer)
        client = peer.node.create_client(Capture, 'capture')
        # no simulated camera yet: a clear failure, and the driver keeps serving
        r = peer.call(client, Capture.Request(), timeout=20.0)
        assert not r.success and 'is sim_camera running' in r.message
        cam_params = {'rig_file': rig_file, 'noise': True, 'seed': 3,
                      'initial_features': S0, 'initial_roll': ROLL}
        with NodeProcess('slvs_sim', 'sim_camera', params=cam_params) as camera:
            wait_until(lambda: peer.node.count_subscribers('projector/pattern') > 0, 30.0,
                       what='sim_camera subscribed to projector/pattern')
            results = []

            def capture_answered():  # until the driver, too, has matched sim_camera
                results.append(peer.call(client, Capture.Request(timeout=30.0), timeout=40.0))
                return results[-1].success or 'is sim_camera running' not in results[-1].message

            wait_until(capture_answered, 30.0, interval=0.2, what='a capture through sim_camera')
            r = results[-1]
            assert r.success, r.message
            assert r.frames == ps.count
            frames = sequence(probe, r.sequence_id, ps.count)
            assert camera.stop() == 0
        assert driver.alive()
        assert driver.stop() == 0, driver.output()

    m0 = frames[0]
    pset = from_metadata(m0.group_periods_px, m0.group_steps, m0.pattern.width_px,
                         m0.pattern.height_px)
    assert pset.groups == ps.groups
    stack = np.stack([frame_image(m) for m in frames])
    assert stack.shape == (ps.count, rig.camera.height, rig.camera.width)
    result = decode(stack, pset)
    truth = Renderer(rig, PipeScene(), ps, noise=None).geometry(
        pose_from_features(S0, ROLL)).U_p
    lit = np.isfinite(truth)
    both = lit & result.valid
    assert lit.sum() > 0.1 * lit.size  # the pipe fills part of the view
    assert both.sum() > 0.9 * lit.sum()
    err = np.abs(result.up[both].astype(np.float64) - truth[both])
    gross = err > 2.0  # fringe-order slips (and the unit phase wrapping at column 911.5)
    print(f'U_p: {both.sum()} of {lit.sum()} lit pixels valid; |error| median '
          f'{np.median(err):.3f} px, 95th percentile {np.percentile(err, 95):.3f} px, '
          f'{gross.sum()} pixels off by > 2 px')
    assert np.median(err) < 0.2
    assert np.percentile(err, 95) < 1.0
    assert gross.mean() < 0.01


@pytest.mark.process
def test_files_backend_replays_bit_exact_in_its_own_process(tmp_path):
    pset = dual_frequency(steps=4, fringes=8, width=64, height=16)
    rng = np.random.default_rng(11)
    seq = [(p, Frame(rng.integers(0, 255, (24, 32), dtype=np.uint8, endpoint=True),
                     1_650_000_000_000_000_000 + 10**6 * p.index)) for p in pset.patterns()]
    write_recording(str(tmp_path), pset, [seq])
    params = {'backend': 'files', 'files.path': str(tmp_path), 'frame_id': 'cam'}
    with NodeProcess('slvs_phase', 'trigger_driver', params=params) as driver, \
            RosPeer() as peer:
        probe = TopicProbe(FringeFrame, 'fringe/frames', RELIABLE, peer=peer)
        client = peer.node.create_client(Capture, 'capture')
        peer.wait_for_publishers('fringe/frames', timeout=20.0)
        wait_until(lambda: driver.alive() and probe.sub.get_publisher_count() > 0, 20.0,
                   what='the driver publisher matched')
        ids = []
        for _ in range(2):
            r = peer.call(client, Capture.Request(), timeout=20.0)
            assert r.success, r.message
            ids.append(r.sequence_id)
        assert ids[1] == ids[0] + 1
        for sid in ids:
            for msg, (p, fr) in zip(sequence(probe, sid, pset.count), seq):
                np.testing.assert_array_equal(frame_image(msg), fr.image)
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == fr.stamp_ns
                assert msg.header.frame_id == 'cam' and msg.pattern.step == p.step
        assert driver.stop() == 0, driver.output()


@pytest.mark.process
def test_bad_start_up_parameters_exit_with_the_reason():
    with NodeProcess('slvs_phase', 'trigger_driver', params={'backend': 'files'}) as driver:
        wait_until(lambda: not driver.alive(), 20.0, what='the driver to exit')
        assert driver.proc.returncode == 2
        assert 'the files backend needs files.path' in driver.output()


def _decoder_node_landed():
    from slvs_phase.nodes import phase_decoder
    return hasattr(phase_decoder, 'PhaseDecoder')


@pytest.mark.process
def test_full_graph_driver_sim_camera_phase_decoder(tmp_path):
    if not _decoder_node_landed():
        pytest.skip('phase_decoder is still the placeholder node')
    from sensor_msgs.msg import Image
    from slvs_sim.render import Renderer
    from slvs_sim.scene import PipeScene

    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)
    rig_file = str(tmp_path / 'rig.yaml')
    save_rig(rig, rig_file)
    ps = default_pattern_set()
    cam_params = {'rig_file': rig_file, 'noise': True, 'seed': 5, 'initial_features': S0,
                  'initial_roll': ROLL}
    driver_params = {'backend': 'sim', 'timing.frame_timeout': 5.0}
    with NodeProcess('slvs_sim', 'sim_camera', params=cam_params) as camera, \
            NodeProcess('slvs_phase', 'phase_decoder') as decoder, \
            NodeProcess('slvs_phase', 'trigger_driver', params=driver_params) as driver, \
            RosPeer() as peer:
        maps = TopicProbe(Image, 'phase/map', QoSProfile(
            depth=2, reliability=ReliabilityPolicy.RELIABLE), peer=peer)
        frames = TopicProbe(FringeFrame, 'fringe/frames', RELIABLE, peer=peer)
        client = peer.node.create_client(Capture, 'capture')
        wait_until(lambda: peer.node.count_subscribers('projector/pattern') > 0
                   and peer.node.count_subscribers('fringe/frames') > 1, 30.0,
                   what='sim_camera and phase_decoder subscribed')
        results = []

        def capture_answered():
            results.append(peer.call(client, Capture.Request(timeout=30.0), timeout=40.0))
            return results[-1].success or 'is sim_camera running' not in results[-1].message

        wait_until(capture_answered, 30.0, interval=0.2, what='a capture through sim_camera')
        assert results[-1].success, results[-1].message
        last = sequence(frames, results[-1].sequence_id, ps.count)[-1]
        up_msg = maps.wait_for(lambda m: m.header.stamp == last.header.stamp, timeout=30.0,
                               what='the phase map of the captured sequence')
        for node in (driver, decoder, camera):
            assert node.stop() == 0, node.output()
    up = image_to_array(up_msg.height, up_msg.width, up_msg.encoding, up_msg.is_bigendian,
                        up_msg.step, up_msg.data).astype(np.float64)
    truth = Renderer(rig, PipeScene(), ps, noise=None).geometry(
        pose_from_features(S0, ROLL)).U_p
    lit = np.isfinite(truth)
    both = lit & np.isfinite(up)
    assert both.sum() > 0.9 * lit.sum()
    err = np.abs(up[both] - truth[both])
    print(f'phase/map: {both.sum()} of {lit.sum()} lit pixels valid; |error| median '
          f'{np.median(err):.3f} px, 95th percentile {np.percentile(err, 95):.3f} px')
    assert np.median(err) < 0.2
    assert np.percentile(err, 95) < 1.0
    assert (err > 2.0).mean() < 0.01
