"""Exposure control and HDR capture at process level, against the simulator's physics.

trigger_driver -> sim_camera (realistic world, 640 x 512) -> phase_decoder, each in its own
process; the test extracts the features from phase/map with the extraction core. World:
realistic simulation (slvs_sim/config/world_realistic.yaml), pose u = w = 0, where the
steel's highlight sits beside the generatrix inside the seam band (slvs_sim README,
exposure margin: the seam fails from x 1.4 of the nominal exposure).
"""

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe, wait_until
from slvs_msgs.msg import FringeFrame
from slvs_msgs.srv import Capture

from slvs_phase.acquisition.exposure import capture_statistics, member_statistics
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.decode import decode
from slvs_phase.extraction import extract
from slvs_phase.patterns import default_pattern_set
from slvs_phase.ros.conversions import image_fields_to_array

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
MAP_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
U_W_0 = [0.05, 0.0, 0.45, 0.0, 0.0]
NOMINAL = 0.008          # s, the realistic world's exposure_time


def array_of(img):
    return image_fields_to_array(img.height, img.width, img.encoding, img.is_bigendian,
                                 img.step, img.data)


def rig_file(tmp_path):
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(2)      # 640 x 512
    path = str(tmp_path / 'rig.yaml')
    save_rig(rig, path)
    return rig, path


def world_file(tmp_path, roughness):
    """The realistic world with the steel's GGX roughness set (the world knob)."""
    from slvs_sim.world import load_world
    import yaml
    d = load_world('realistic').to_dict()
    d['radiometry']['specular_roughness'] = roughness
    path = str(tmp_path / f'world_{roughness}.yaml')
    with open(path, 'w') as f:
        yaml.safe_dump(d, f)
    return path


class Graph:
    """The three processes and a peer with the capture client and the probes."""

    def __init__(self, tmp_path, driver_params, world='realistic'):
        self.rig, path = rig_file(tmp_path)
        self.procs = []
        cam = {'rig_file': path, 'world': world, 'noise': True, 'seed': 3,
               'initial_features': U_W_0, 'initial_roll': 0.0}
        drv = {'backend': 'sim', 'timing.frame_timeout': 10.0, 'timing.max_retries': 1,
               'camera.width': self.rig.camera.width,
               'camera.height': self.rig.camera.height}
        drv.update(driver_params)
        self.driver = NodeProcess('slvs_phase', 'trigger_driver', params=drv)
        self.camera = NodeProcess('slvs_sim', 'sim_camera', params=cam)
        self.decoder = NodeProcess('slvs_phase', 'phase_decoder',
                                   params={'sequence_timeout': 60.0})
        self.procs = [self.driver, self.camera, self.decoder]
        self.peer = RosPeer()
        self.frames = TopicProbe(FringeFrame, 'fringe/frames', RELIABLE, peer=self.peer)
        self.maps = TopicProbe(Image, 'phase/map', MAP_QOS, peer=self.peer)
        self.client = self.peer.node.create_client(Capture, 'capture')
        wait_until(lambda: self.peer.node.count_subscribers('projector/pattern') > 0 and
                   self.peer.node.count_subscribers('fringe/frames') > 1 and
                   self.maps.sub.get_publisher_count() > 0, 60.0,
                   what='driver, sim_camera and phase_decoder up')

    def capture(self):
        """One capture; returns (response, its phase/map message)."""
        results = []

        def answered():     # until the driver, too, has matched sim_camera
            results.append(self.peer.call(self.client, Capture.Request(timeout=60.0),
                                          timeout=120.0))
            return results[-1].success or 'is sim_camera running' not in results[-1].message

        wait_until(answered, 60.0, interval=0.2, what='a capture through sim_camera')
        r = results[-1]
        assert r.success, r.message
        last = self.frames.wait_for(
            lambda m: m.sequence_id == r.sequence_id and m.index == m.count - 1,
            timeout=60.0, what=f'sequence {r.sequence_id}')
        stamp = (last.header.stamp.sec, last.header.stamp.nanosec)
        msg = self.maps.wait_for(lambda m: (m.header.stamp.sec, m.header.stamp.nanosec) ==
                                 stamp, timeout=60.0, what=f'the map of {r.sequence_id}')
        return r, msg

    def sequence_frames(self, sequence_id):
        return [m for m in self.frames.messages if m.sequence_id == sequence_id]

    def close(self):
        # generous: three processes end at once on a loaded 2-core machine
        codes = [p.stop(timeout=30.0) for p in self.procs]
        self.peer.close()
        return codes


@pytest.mark.process
def test_exposure_control_brings_an_overexposed_capture_back(tmp_path):
    g = Graph(tmp_path, {'exposure.control': True, 'exposure.initial': 2 * NOMINAL})
    try:
        outcomes = []
        for _ in range(4):                  # bounded: the start and three corrections
            r, msg = g.capture()
            frames = g.sequence_frames(r.sequence_id)
            assert {f.exposure_count for f in frames} == {1}
            up = array_of(msg)
            ex = extract(up, g.rig)
            st = capture_statistics([member_statistics(
                [array_of(f.image) for f in frames], default_pattern_set().patterns())])
            outcomes.append((frames[0].exposure_time, bool(ex.axis_valid and ex.seam_valid),
                             ex.reason, st.saturated / st.lit, float(np.isfinite(up).mean())))
            if outcomes[-1][1]:
                break
        out = g.driver.output()
    finally:
        codes = g.close()
    print(outcomes)
    # x 2: the highlight saturates (the seam band fails today, README margin table; the
    # extraction's outcome is printed, not asserted, so a better extractor keeps this test)
    assert outcomes[0][0] == pytest.approx(2 * NOMINAL)
    assert outcomes[0][3] > 0.2                      # > 20 % of the lit pixels saturated
    assert outcomes[-1][1], outcomes                # valid features
    assert outcomes[-1][0] < outcomes[0][0]
    assert outcomes[-1][3] <= 0.02                   # exposure.max_saturated
    assert outcomes[-1][4] > 1.5 * outcomes[0][4]    # the highlight's pixels are back
    assert 'exposure 16.000 -> ' in out and 'saturated' in out, out[-2000:]
    lines = [ln for ln in out.splitlines() if ': exposure ' in ln]
    assert len(lines) == len(outcomes)              # one logged adjustment per capture
    assert codes == [0, 0, 0]


@pytest.mark.process
def test_hdr_capture_fills_the_highlight_on_polished_steel(tmp_path):
    world = world_file(tmp_path, 0.05)
    g = Graph(tmp_path, {'exposure.hdr_exposures': 2, 'exposure.hdr_ratio': 4.0,
                         'exposure.initial': 2 * NOMINAL}, world=world)
    try:
        r, msg = g.capture()
        last = g.sequence_frames(r.sequence_id)
        first = g.sequence_frames(r.sequence_id - 1)
    finally:
        codes = g.close()
    assert r.frames == 2 * len(last)
    assert [f.exposure_index for f in (first[0], last[0])] == [0, 1]
    assert [f.exposure_time for f in (first[0], last[0])] == \
        pytest.approx([NOMINAL, 4 * NOMINAL])
    ps = default_pattern_set()
    members = [decode(np.stack([array_of(f.image) for f in fr]), ps) for fr in (first, last)]
    fused = array_of(msg)
    fused_valid = np.isfinite(fused).mean()
    long_ = members[1]
    # the long exposure: a hole at the highlight, and the seam lost in it
    assert long_.n_saturated > 0.01 * long_.n_pixels
    ex_long = extract(long_.up, g.rig)
    assert not (ex_long.axis_valid and ex_long.seam_valid)
    union = members[0].valid | members[1].valid
    assert fused_valid > max(m.valid_fraction for m in members)
    assert fused_valid >= 0.99 * union.mean()      # every pixel some exposure gave
    print(f'valid: exposures {[round(m.valid_fraction, 4) for m in members]}, fused '
          f'{fused_valid:.4f}; long exposure: {ex_long.reason}')
    ex = extract(fused, g.rig)
    assert ex.axis_valid and ex.seam_valid, ex.reason
    assert codes == [0, 0, 0]
