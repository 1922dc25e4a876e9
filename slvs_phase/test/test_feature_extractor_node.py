"""feature_extractor as a process: phase maps in, axis / seam / features / markers out."""

import math

import numpy as np
import pytest

from slvs_phase.calibration import (default_rig, rig_to_camera_info_fields,
                                    save_rig)
from slvs_phase.cylinder import axis_from_pose, render_phase_map
from slvs_phase.features import pose_from_features
from slvs_phase.ros.conversions import array_to_image_fields

rclpy = pytest.importorskip('rclpy')
testing = pytest.importorskip('slvs_bringup.testing')

pytestmark = pytest.mark.process


def image_msg(array, sec, encoding=None):
    from sensor_msgs.msg import Image
    msg = Image(**array_to_image_fields(array, encoding))
    msg.header.stamp.sec = sec
    msg.header.frame_id = 'camera_optical_frame'
    return msg


def info_msg(fields):
    from sensor_msgs.msg import CameraInfo
    m = CameraInfo(width=fields['width'], height=fields['height'],
                   distortion_model=fields['distortion_model'], d=fields['d'],
                   k=fields['k'], r=fields['r'], p=fields['p'])
    m.header.frame_id = fields['frame_id']
    return m


def run_graph(params, feed_info):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from slvs_msgs.msg import CylinderAxis, SeamCenter, ServoFeatures
    from visualization_msgs.msg import MarkerArray
    rig = default_rig(2)
    T = pose_from_features((0.05, 0.0, 0.45, 0.8, 1.0))
    up = render_phase_map(rig, T).astype(np.float32)
    with testing.NodeProcess('slvs_phase', 'feature_extractor', params=params) as proc, \
            testing.RosPeer() as peer:
        feats = testing.TopicProbe(ServoFeatures, 'features', peer=peer)
        axes = testing.TopicProbe(CylinderAxis, 'features/axis', peer=peer)
        seams = testing.TopicProbe(SeamCenter, 'features/seam', peer=peer)
        marks = testing.TopicProbe(MarkerArray, 'features/markers', peer=peer)
        if feed_info:
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            cam, prj = rig_to_camera_info_fields(rig)
            pc = peer.node.create_publisher(CameraInfo, 'camera/camera_info', latched)
            pp = peer.node.create_publisher(CameraInfo, 'projector/camera_info', latched)
            pc.publish(info_msg(cam))
            pp.publish(info_msg(prj))
        pub = peer.node.create_publisher(Image, 'phase/map', 2)
        peer.wait_for_subscribers(pub, timeout=20.0)
        testing.wait_until(lambda: feats.sub.get_publisher_count() > 0, 20.0,
                           what='feature_extractor publishing features')
        # markers are built only while someone subscribes: let the node see the probe
        testing.wait_until(lambda: marks.sub.get_publisher_count() > 0, 20.0,
                           what='feature_extractor publishing markers')

        def send_until(msg, stamp_sec, timeout=60.0):
            # the rig may arrive on camera_info after the first map: resend until valid
            got = []

            def poll():
                pub.publish(msg)
                try:
                    got.append(feats.wait_for(lambda m: m.header.stamp.sec == stamp_sec
                                              and (m.valid or not feed_info or
                                                   'no rig calibration' not in m.reason),
                                              timeout=2.0))
                except testing.WaitTimeout:
                    return False
                return True
            testing.wait_until(poll, timeout, what='features for the phase map')
            return got[-1]

        f = send_until(image_msg(up, 7), 7)
        assert f.valid, f.reason
        axis, S = axis_from_pose(T)
        assert abs(f.x_o - axis.x_o) < 1e-6 and abs(f.z_o - axis.z_o) < 1e-6
        assert abs(f.u - axis.u) < 1e-6 and abs(f.w - axis.w) < 1e-6
        assert abs(f.y_s - S[1]) < 0.05e-3
        assert f.axis_stamp.sec == 7 and f.seam_stamp.sec == 7

        # the first answers to map 7 may predate the rig (camera_info): skip those
        def answered(m):
            return m.header.stamp.sec == 7 and 'no rig calibration' not in m.reason
        a = axes.wait_for(answered)
        assert a.valid and a.method == 'generatrix' and a.points_used > 30
        assert a.radius == pytest.approx(0.051)
        s = seams.wait_for(answered)
        assert s.valid and s.width == pytest.approx(0.002, abs=0.2e-3)
        m = marks.wait_for(lambda m: any(k.ns == 'axis' for k in m.markers))
        assert {k.ns for k in m.markers} >= {'axis', 'generatrix', 'seam'}
        # wrong encoding and wrong size: invalid with a reason, the node carries on
        bad = send_until(image_msg(np.zeros(up.shape, np.uint8), 8, 'mono8'), 8)
        assert not bad.valid and 'encoding' in bad.reason and math.isnan(bad.x_o)
        small = send_until(image_msg(up[:100, :100], 9), 9)
        assert not small.valid and '100 x 100' in small.reason
        assert proc.alive()
        for p in (feats, axes, seams, marks):
            p.close()
        assert proc.stop() == 0


def test_node_with_calibration_file(tmp_path):
    path = tmp_path / 'rig.yaml'
    save_rig(default_rig(2), path)
    run_graph({'calibration_file': str(path), 'radius': 0.051}, feed_info=False)


def test_node_with_camera_info():
    run_graph({'radius': 0.051}, feed_info=True)
