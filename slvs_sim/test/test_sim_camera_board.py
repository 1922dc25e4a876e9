"""sim_camera `scene: board` at process level: the calibration sequence's patterns rendered.

White / black (flat), column and row fringes: each noise-free image equals what
slvs_sim.target.TargetRenderer makes of the same board pose (the camera placed where the
board pose c_T_target puts it, the board at `board_pose` in the world).
"""

from builtin_interfaces.msg import Time
import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from slvs_bringup.testing import NodeProcess, RosPeer, TopicProbe
from slvs_msgs.msg import FringePattern, PatternRequest
from slvs_phase.calibrate.board import Board
from slvs_phase.calibration import default_rig, save_rig
from slvs_phase.patterns import calibration_sequence
from slvs_phase.ros.conversions import (image_fields_to_array as image_to_array,
                                        matrix_to_vector, vector_to_matrix)
from slvs_sim import target

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
DIRECTION = {'flat': FringePattern.DIRECTION_FLAT, 'columns': FringePattern.DIRECTION_COLUMNS,
             'rows': FringePattern.DIRECTION_ROWS}


def request(frame, seq, stamp_ns):
    req = PatternRequest()
    req.header.stamp = Time(sec=200, nanosec=stamp_ns)
    req.sequence_id, req.index, req.count = 3, frame.index, seq.count
    fp = req.pattern
    fp.direction, fp.level = DIRECTION[frame.direction], frame.level
    fp.group, fp.period_px, fp.steps, fp.step = (frame.group, frame.period_px, frame.steps,
                                                 frame.step)
    fp.phase_shift, fp.width_px, fp.height_px = frame.phase_shift, seq.width, seq.height
    return req


@pytest.mark.process
def test_board_scene_renders_flat_column_and_row_patterns(tmp_path):
    rig = default_rig(2)
    rig.camera = rig.camera.scaled(4)            # 320 x 256
    path = tmp_path / 'rig.yaml'
    save_rig(rig, path)
    board = Board()
    c_T_target = target.random_board_poses(board, 1, seed=3)[0]
    w_T_board = vector_to_matrix(target.SIM_W_T_BOARD, 'board')
    w_T_c = w_T_board @ np.linalg.inv(c_T_target)
    params = {'rig_file': str(path), 'noise': False, 'scene': 'board',
              'initial_pose_from': 'camera_pose',
              'initial_camera_pose': list(matrix_to_vector(w_T_c))}
    seq = calibration_sequence()
    frames = seq.patterns()
    chosen = [frames[0], frames[1], frames[5], frames[13], frames[25], frames[39]]
    assert [f.direction for f in chosen] == ['flat', 'flat', 'columns', 'columns', 'rows',
                                             'rows']
    with NodeProcess('slvs_sim', 'sim_camera', params=params) as node, RosPeer() as peer:
        images = TopicProbe(Image, 'camera/image_raw', RELIABLE, peer=peer)
        pub = peer.node.create_publisher(PatternRequest, 'projector/pattern', RELIABLE)
        peer.wait_for_subscribers(pub, timeout=20.0)
        reqs = [request(f, seq, 1000 * k) for k, f in enumerate(chosen)]
        for r in reqs:
            pub.publish(r)
        got = images.wait_count(len(reqs), timeout=60.0)
        assert [m.header.stamp for m in got] == [r.header.stamp for r in reqs], node.output()
        ref = target.TargetRenderer(rig, board, noise=None)
        geom = ref.geometry(np.linalg.inv(w_T_c) @ w_T_board)
        for m, f in zip(got, chosen):
            img = image_to_array(m.height, m.width, m.encoding, m.is_bigendian, m.step, m.data)
            want = ref.frame(geom, f.pattern)
            np.testing.assert_array_equal(img, want, err_msg=f'frame {f.index} {f.direction}')
        white, black = [image_to_array(m.height, m.width, m.encoding, m.is_bigendian, m.step,
                                       m.data).astype(int) for m in got[:2]]
        assert (white - black)[geom.lit_mask & geom.board_mask].mean() > 20   # lit board
