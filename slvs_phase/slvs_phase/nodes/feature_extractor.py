"""The feature_extractor node: phase map in, cylinder axis, seam centre and servo features out.

Subscribes:
    phase/map (sensor_msgs/Image 32FC1, U_p in projector px, NaN invalid; reliable, depth 2);
    from a phase_decoder composed in the same process (same rclpy Context) the map comes
    in-process without a copy (`slvs_phase.nodes.intra_process`), and its middleware twin,
    if any, is dropped
    camera/camera_info, projector/camera_info (sensor_msgs/CameraInfo; reliable, transient
    local) unless `calibration_file` is set; the projector convention is
    slvs_phase.calibration.rig_to_camera_info_fields.

Publishes (stamps carried from the phase map):
    features/axis (slvs_msgs/CylinderAxis), features/seam (slvs_msgs/SeamCenter),
    features (slvs_msgs/ServoFeatures), features/markers (visualization_msgs/MarkerArray).

ROS parameters:
    radius (m, pipe outer radius), method ('generatrix' | 'cylinder_fit'), threads (kernel
    threads: 1 serial, the default; 0 all cores),
    calibration_file (rig YAML; '' = from camera_info topics; read-only).

Every map gets an answer: invalid input (wrong encoding or size, no calibration yet, no
pipe, ...) is published as invalid features with the reason, never as numbers. Extraction
runs on a worker thread fed by a one-slot drop-oldest queue, so a slow frame never blocks
the executor.
"""

import collections
import math
import threading

from geometry_msgs.msg import Point
import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from slvs_msgs.msg import CylinderAxis, SeamCenter, ServoFeatures
# (flake8 google order, slvs_phase counted as third party: one alphabetical block)
from slvs_phase.calibration import load_rig, rig_from_camera_info_fields
from slvs_phase.extraction import extract, ExtractionParams, METHODS, rig_geometry
from slvs_phase.extraction_backend import backend as extraction_backend
from slvs_phase.image_conversions import image_to_array
from slvs_phase.nodes import intra_process
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

NAN = float('nan')


def camera_info_fields(msg):
    """The CameraInfo fields that slvs_phase.calibration reads, as a dict."""
    return {'width': msg.width, 'height': msg.height, 'k': list(msg.k), 'd': list(msg.d),
            'r': list(msg.r), 'p': list(msg.p), 'frame_id': msg.header.frame_id}


class FeatureExtractor(Node):
    """feature_extractor: see the module docstring for topics and parameters."""

    def __init__(self, **kwargs):
        super().__init__('feature_extractor', namespace='slvs', **kwargs)
        self.declare_parameter('radius', 0.051, ParameterDescriptor(
            description='pipe outer radius, m',
            floating_point_range=[FloatingPointRange(from_value=0.001, to_value=2.0)]))
        self.declare_parameter('method', 'generatrix', ParameterDescriptor(
            description='axis extraction: generatrix (default) or cylinder_fit'))
        self.declare_parameter('threads', 1, ParameterDescriptor(
            description='kernel threads: 1 serial (default: steady on a loaded machine), 0 all '
                        'cores, n (parallel kernels share a lock with the decoder)',
            integer_range=[IntegerRange(from_value=0, to_value=256, step=1)]))
        self.declare_parameter('calibration_file', '', ParameterDescriptor(
            description="rig calibration YAML; '' takes the rig from the camera_info topics",
            read_only=True))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._params = ExtractionParams(radius=self.get_parameter('radius').value,
                                        method=self._checked_method(
                                            self.get_parameter('method').value),
                                        threads=self.get_parameter('threads').value)
        self._rig = None
        self._cam_info = self._proj_info = None
        self._lock = threading.Lock()
        path = self.get_parameter('calibration_file').value
        if path:
            self._rig = load_rig(path)  # ValueError names what is wrong: fail at start
            rig_geometry(self._rig)
        else:
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.create_subscription(CameraInfo, 'camera/camera_info',
                                     lambda m: self._on_info(m, 'camera'), latched)
            self.create_subscription(CameraInfo, 'projector/camera_info',
                                     lambda m: self._on_info(m, 'projector'), latched)
        reliable10 = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pub_axis = self.create_publisher(CylinderAxis, 'features/axis', reliable10)
        self._pub_seam = self.create_publisher(SeamCenter, 'features/seam', reliable10)
        self._pub_features = self.create_publisher(ServoFeatures, 'features', reliable10)
        self._pub_markers = self.create_publisher(MarkerArray, 'features/markers', reliable10)
        # compile (or load from numba's cache) the extraction kernels before the first map
        extraction_backend('auto').warm_up(parallel=self._params.threads != 1)
        self._queue = collections.deque(maxlen=1)
        self._cond = threading.Condition()
        self._stop = False
        self._worker = threading.Thread(target=self._work, name='feature_extractor',
                                        daemon=True)
        self._worker.start()
        self._map_sub = self.create_subscription(
            Image, 'phase/map', self._on_map,
            QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        self._local_seen = intra_process.SeenStamps()
        self._local_sub = intra_process.subscribe(self.context, self._map_sub.topic_name,
                                                  self._on_local_map, also_middleware=True)

    # -- parameters and calibration ------------------------------------------------------

    @staticmethod
    def _checked_method(method):
        if method not in METHODS:
            raise ValueError(f'method must be one of {", ".join(METHODS)}, got {method!r}')
        return method

    def _on_set_parameters(self, params):
        radius, method = self._params.radius, self._params.method
        threads = self._params.threads
        for p in params:
            if p.name == 'radius':
                if not (isinstance(p.value, float) and math.isfinite(p.value)
                        and 0.001 <= p.value <= 2.0):
                    return SetParametersResult(successful=False,
                                               reason='radius must be 0.001 .. 2 m')
                radius = p.value
            elif p.name == 'method':
                if p.value not in METHODS:
                    return SetParametersResult(
                        successful=False, reason=f'method must be one of {", ".join(METHODS)}')
                method = p.value
            elif p.name == 'threads':
                if not (isinstance(p.value, int) and 0 <= p.value <= 256):
                    return SetParametersResult(successful=False,
                                               reason='threads must be an integer 0 .. 256')
                threads = p.value
        with self._lock:
            self._params = ExtractionParams(radius=radius, method=method, threads=threads)
        return SetParametersResult(successful=True)

    def _on_info(self, msg, which):
        if which == 'camera':
            self._cam_info = camera_info_fields(msg)
        else:
            self._proj_info = camera_info_fields(msg)
        if self._cam_info is None or self._proj_info is None:
            return
        try:
            rig = rig_from_camera_info_fields(self._cam_info, self._proj_info)
            rig_geometry(rig)
        except ValueError as exc:
            self.get_logger().warning(f'ignoring camera_info: {exc}')
            return
        with self._lock:
            self._rig = rig

    # -- phase maps ------------------------------------------------------------------------

    def _on_map(self, msg):
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        if self._local_seen.take(stamp_ns, msg.header.frame_id):
            return              # the in-process twin of a map already taken
        self._enqueue(msg)

    def _on_local_map(self, item):
        self._local_seen.add(item.stamp_ns, item.frame_id)
        self._enqueue(item)

    def _enqueue(self, item):
        with self._cond:
            self._queue.append(item)  # drops the oldest unprocessed map
            self._cond.notify()

    def _work(self):
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                msg = self._queue.popleft()
            try:
                self._process(msg)
            except Exception as exc:  # a bad frame must never kill the node
                self.get_logger().error(f'feature extraction failed: {exc!r}')

    def _process(self, msg):
        with self._lock:
            rig, params = self._rig, self._params
        if isinstance(msg, intra_process.LocalImage):
            header = Header(frame_id=msg.frame_id)
            header.stamp.sec, header.stamp.nanosec = divmod(msg.stamp_ns, 10**9)
        else:
            header = msg.header
        frame_id = header.frame_id or (rig.camera_frame if rig else 'camera_optical_frame')
        if rig is None:
            self._publish_invalid(header, frame_id, 'no rig calibration yet (waiting for '
                                  'camera/camera_info and projector/camera_info)', params)
            return
        if isinstance(msg, intra_process.LocalImage):
            up = msg.data
        else:
            try:
                up = image_to_array(msg.height, msg.width, msg.encoding, msg.is_bigendian,
                                    msg.step, msg.data, accept=('32FC1',))
            except ValueError as exc:
                self.get_logger().warning(f'phase map refused: {exc}',
                                          throttle_duration_sec=5.0)
                self._publish_invalid(header, frame_id, f'phase map refused: {exc}', params)
                return
        res = extract(up, rig, params)
        if not res.valid:
            self.get_logger().warning(f'invalid features: {res.reason}',
                                      throttle_duration_sec=5.0)
        self._publish(header, frame_id, res, params)

    def _publish_invalid(self, header, frame_id, reason, params):
        from slvs_phase.extraction import ExtractionResult
        res = ExtractionResult(np.full(5, np.nan), False, reason, axis_reason=reason,
                               seam_reason=reason, method=params.method,
                               radius=params.radius)
        self._publish(header, frame_id, res, params)

    def _publish(self, header, frame_id, res, params):
        stamp = header.stamp
        axis = CylinderAxis()
        axis.header.stamp, axis.header.frame_id = stamp, frame_id
        axis.method = res.method or params.method
        axis.valid, axis.reason = bool(res.axis_valid), res.axis_reason
        if res.axis_valid:
            a = res.axis
            axis.point = Point(x=a.x_o, y=0.0, z=a.z_o)
            axis.u, axis.w = a.u, a.w
            axis.radius, axis.fit_residual = float(res.radius), float(res.fit_residual)
            axis.points_used = int(res.points_used)
        else:
            axis.point = Point(x=NAN, y=NAN, z=NAN)
            axis.u = axis.w = axis.radius = axis.fit_residual = NAN
        seam = SeamCenter()
        seam.header.stamp, seam.header.frame_id = stamp, frame_id
        seam.valid = bool(res.seam_valid)
        seam.reason = res.seam_reason if not res.seam_valid else ''
        if res.seam_valid:
            S = res.seam_point
            seam.point = Point(x=float(S[0]), y=float(S[1]), z=float(S[2]))
            seam.width, seam.points_used = float(res.seam_width), int(res.seam_points_used)
        else:
            seam.point = Point(x=NAN, y=NAN, z=NAN)
            seam.width = NAN
        feat = ServoFeatures()
        feat.header.stamp, feat.header.frame_id = stamp, frame_id
        feat.valid, feat.reason = bool(res.valid), res.reason
        s = res.s if res.valid else np.full(5, np.nan)
        feat.x_o, feat.y_s, feat.z_o, feat.u, feat.w = (float(v) for v in s)
        feat.axis_stamp = feat.seam_stamp = stamp
        self._pub_features.publish(feat)       # first: the servo loop waits on it
        self._pub_axis.publish(axis)
        self._pub_seam.publish(seam)
        if self._pub_markers.get_subscription_count() > 0:
            self._pub_markers.publish(self._markers(header, frame_id, res))

    def _markers(self, header, frame_id, res):
        out = MarkerArray()
        clear = Marker(action=Marker.DELETEALL)
        clear.header.frame_id = frame_id
        out.markers.append(clear)
        if not res.axis_valid:
            return out

        def marker(mid, ns, mtype, rgba, scale):
            m = Marker()
            m.header.stamp, m.header.frame_id = header.stamp, frame_id
            m.ns, m.id, m.type, m.action = ns, mid, mtype, Marker.ADD
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = scale
            m.color.r, m.color.g, m.color.b, m.color.a = rgba
            return m

        G = res.generatrix_points
        ys = (G[:, 1].min(), G[:, 1].max()) if G.shape[0] else (-0.1, 0.1)
        ax = marker(0, 'axis', Marker.LINE_STRIP, (0.1, 0.9, 0.1, 1.0), 0.001)
        ax.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                     for p in res.axis.at_y(np.array(ys))]
        out.markers.append(ax)
        if G.shape[0]:
            gm = marker(1, 'generatrix', Marker.POINTS, (1.0, 0.6, 0.0, 1.0), 0.0008)
            step = max(1, G.shape[0] // 400)
            gm.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in G[::step]]
            out.markers.append(gm)
        if res.seam_valid:
            sm = marker(2, 'seam', Marker.SPHERE, (0.9, 0.1, 0.1, 0.9),
                        max(float(res.seam_width), 0.001))
            S = res.seam_point
            sm.pose.position = Point(x=float(S[0]), y=float(S[1]), z=float(S[2]))
            out.markers.append(sm)
        return out

    def destroy_node(self):
        self._local_sub.close()
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._worker.is_alive():
            self._worker.join(5.0)
        return super().destroy_node()


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = FeatureExtractor()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
