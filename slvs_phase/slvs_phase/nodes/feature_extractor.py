"""The feature_extractor node: phase map in, cylinder axis, seam centre and servo features out.

Subscribes:
    phase/map (sensor_msgs/Image 32FC1, U_p in projector px, NaN invalid; reliable, depth 2);
    from a phase_decoder composed in the same process (same rclpy Context) the map comes
    in-process without a copy (`slvs_phase.nodes.intra_process`), and its middleware twin,
    if any, is dropped
    camera/camera_info, projector/camera_info (sensor_msgs/CameraInfo; reliable, transient
    local) unless `calibration_file` is set; the projector convention is
    slvs_phase.calibration.rig_to_camera_info_fields.
    phase/modulation (sensor_msgs/Image 32FC1, the decoder's B'; sensor data QoS), for the
    sub-pixel seam (`seam_modulation`); a composed decoder hands its modulation over with
    the map instead, and this subscription is registered in-process too
    (`intra_process`, also_middleware), so that the decoder builds no modulation Image for
    it.

Publishes (stamps carried from the phase map):
    features/axis (slvs_msgs/CylinderAxis), features/seam (slvs_msgs/SeamCenter),
    features (slvs_msgs/ServoFeatures), features/markers (visualization_msgs/MarkerArray).

ROS parameters: `PARAMETER_CLASSES` (ExtractionParams: radius, method, threads;
FeatureExtractorNodeParams: calibration_file, seam_modulation, seam_modulation_wait); the
package README's table is generated from them.

The sub-pixel seam needs the modulation map of the same sequence as the phase map. Across
processes the two messages are paired by exact header stamp and frame_id: the worker
extracts the axis first and only then waits for the modulation, at most
`seam_modulation_wait` (the decoder publishes it right after the map, so the wait mostly
overlaps the axis extraction). A modulation that does not come, or that does not fit
(encoding, size), leaves the binary seam, with the reason logged once per reason; after
three maps in a row whose modulation never came (a decoder with publish_modulation off)
the node stops waiting until a modulation message arrives again.

Every map gets an answer: invalid input (wrong encoding or size, no calibration yet, no
pipe, ...) is published as invalid features with the reason, never as numbers. Extraction
runs on a worker thread fed by a one-slot drop-oldest queue, so a slow frame never blocks
the executor.
"""

import collections
from dataclasses import dataclass
import threading
import time

from geometry_msgs.msg import Point
import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from slvs_msgs.msg import CylinderAxis, SeamCenter, ServoFeatures
# (flake8 google order, slvs_phase counted as third party: one alphabetical block)
from slvs_phase.calibration import load_rig, rig_from_camera_info_fields
from slvs_phase.extraction import extract, ExtractionParams, rig_geometry
from slvs_phase.extraction_backend import backend as extraction_backend
from slvs_phase.nodes import intra_process
from slvs_phase.parameters import param
from slvs_phase.ros.conversions import (
    array_to_features, cylinder_axis_msg, image_to_array, ns_to_stamp, seam_center_msg)
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray


@dataclass(frozen=True)
class FeatureExtractorNodeParams:
    """The feature_extractor's parameters that belong to no core (the rest: ExtractionParams)."""

    calibration_file: str = param(
        '', "rig calibration YAML; '' takes the rig from the camera_info topics",
        read_only=True)
    seam_modulation: bool = param(
        True, "sub-pixel seam from the decoder's modulation map (composed: handed over with "
        'the map; else phase/modulation paired by stamp); false: the binary seam',
        read_only=True)
    seam_modulation_wait: float = param(
        0.1, 'longest wait for the phase/modulation of a map after its axis is extracted; '
        'then the binary seam', 's', lo=0.0, hi=1.0)


#: the parameter classes of this node, in declaration order (README table, YAML tests)
PARAMETER_CLASSES = (ExtractionParams, FeatureExtractorNodeParams)


def camera_info_fields(msg):
    """The CameraInfo fields that slvs_phase.calibration reads, as a dict."""
    return {'width': msg.width, 'height': msg.height, 'k': list(msg.k), 'd': list(msg.d),
            'r': list(msg.r), 'p': list(msg.p), 'frame_id': msg.header.frame_id}


class FeatureExtractor(Node):
    """feature_extractor: see the module docstring for topics and parameters."""

    def __init__(self, **kwargs):
        super().__init__('feature_extractor', namespace='slvs', **kwargs)
        self._lock = threading.Lock()
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES,
                                         on_change=self._on_parameters_changed)
        self._params = self.parameters.build(ExtractionParams)
        self._node_params = self.parameters.build(FeatureExtractorNodeParams)
        self._rig = None
        self._cam_info = self._proj_info = None
        path = self.parameters['calibration_file']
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
        self._modulation = ModulationPairing()
        self._mod_sub = self._mod_local = None
        if self._node_params.seam_modulation:
            self._mod_sub = self.create_subscription(
                Image, 'phase/modulation', self._on_modulation, qos_profile_sensor_data)
            # the map's LocalImage carries the modulation: registered only to be counted
            self._mod_local = intra_process.subscribe(
                self.context, self._mod_sub.topic_name, lambda item: None,
                also_middleware=True)
        self.seam_fallback = ''     # the last reason the binary seam stood (for tests, logs)
        self._fallbacks_logged = set()
        self._edges_logged = False
        self._local_seen = intra_process.SeenStamps()
        self._local_sub = intra_process.subscribe(self.context, self._map_sub.topic_name,
                                                  self._on_local_map, also_middleware=True)
        self.get_logger().info(
            f'feature_extractor ready: phase/map -> features ({self._params.method}, '
            f'radius {self._params.radius} m, rig from '
            f'{path or "camera_info topics"})')

    # -- parameters and calibration ------------------------------------------------------

    def _on_parameters_changed(self, changed):
        params = self.parameters.build(ExtractionParams)
        node_params = self.parameters.build(FeatureExtractorNodeParams)
        with self._lock:
            self._params = params
            self._node_params = node_params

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

    def _on_modulation(self, msg):
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self._modulation.add(stamp_ns, msg.header.frame_id, msg)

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
            rig, params, node_params = self._rig, self._params, self._node_params
        if isinstance(msg, intra_process.LocalImage):
            header = Header(frame_id=msg.frame_id)
            ns_to_stamp(msg.stamp_ns, header.stamp)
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
                up = image_to_array(msg, accept=('32FC1',))
            except ValueError as exc:
                self.get_logger().warning(f'phase map refused: {exc}',
                                          throttle_duration_sec=5.0)
                self._publish_invalid(header, frame_id, f'phase map refused: {exc}', params)
                return
        modulation, why = None, ['']
        if node_params.seam_modulation:
            if isinstance(msg, intra_process.LocalImage):
                modulation = msg.modulation
                why[0] = '' if modulation is not None else \
                    'the in-process phase map came without its modulation'
            else:
                stamp_ns = header.stamp.sec * 10**9 + header.stamp.nanosec

                def modulation():
                    mod, why[0] = self._modulation.take(
                        stamp_ns, header.frame_id, node_params.seam_modulation_wait)
                    return mod
        res = extract(up, rig, params, modulation=modulation)
        if res.seam_valid and node_params.seam_modulation:
            reason = '' if res.seam_method == 'edges' else \
                (why[0] or res.seam_fallback_reason)
            self.seam_fallback = reason
            if not reason and not self._edges_logged:
                self._edges_logged = True
                source = 'in-process' if isinstance(msg, intra_process.LocalImage) \
                    else 'phase/modulation'
                self.get_logger().info(f'sub-pixel seam: gap edges in the modulation map '
                                       f'({source})')
            kind = reason.split(' (')[0]       # once per kind of reason, not per stamp
            if reason and kind not in self._fallbacks_logged and \
                    len(self._fallbacks_logged) < 32:
                self._fallbacks_logged.add(kind)
                self.get_logger().warning(f'binary seam (not sub-pixel): {reason}')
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
        header = Header(stamp=header.stamp, frame_id=frame_id)
        a = res.axis if res.axis_valid else None
        axis = cylinder_axis_msg(
            header, res.method or params.method, res.axis_valid, res.axis_reason,
            point=None if a is None else (a.x_o, 0.0, a.z_o),
            u=np.nan if a is None else a.u, w=np.nan if a is None else a.w,
            radius=res.radius, fit_residual=res.fit_residual, points_used=res.points_used)
        seam = seam_center_msg(header, res.seam_valid, res.seam_reason, point=res.seam_point,
                               width=res.seam_width, points_used=res.seam_points_used)
        feat = array_to_features(res.s, header, valid=res.valid, reason=res.reason)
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
        if self._mod_local is not None:
            self._mod_local.close()
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._worker.is_alive():
            self._worker.join(5.0)
        return super().destroy_node()


class ModulationPairing:
    """The last few phase/modulation messages by (stamp_ns, frame_id), taken by a waiter.

    `add` runs on the executor, `take` on the worker; `take` converts the message it
    returns (32FC1 only) and never raises: it gives (array or None, reason).
    """

    #: after this many maps in a row without any modulation message, `take` does not wait
    MAX_MISSES = 3

    def __init__(self, size=4):
        self._msgs = collections.OrderedDict()
        self._size = size
        self._cond = threading.Condition()
        self._misses = 0            # takes in a row that timed out with no message since
        self._last_key = None

    def add(self, stamp_ns, frame_id, msg):
        with self._cond:
            key = (int(stamp_ns), str(frame_id))
            self._msgs[key] = msg
            self._msgs.move_to_end(key)
            while len(self._msgs) > self._size:
                self._msgs.popitem(last=False)
            self._misses, self._last_key = 0, key
            self._cond.notify_all()

    def take(self, stamp_ns, frame_id, timeout):
        """(modulation array or None, reason) of the map with this stamp; waits <= timeout s."""
        key = (int(stamp_ns), str(frame_id))
        with self._cond:
            live = self._misses < self.MAX_MISSES
            end = time.monotonic() + (timeout if live else 0.0)
            while key not in self._msgs:
                left = end - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            msg = self._msgs.pop(key, None)
            if msg is None:
                self._misses += 1
            last_key = self._last_key
        if msg is None:
            if not live:
                return None, (f'no phase/modulation message since {self.MAX_MISSES} maps '
                              f'(not waiting for it until one comes)')
            if last_key is None:
                return None, 'no phase/modulation message received'
            return None, (f"no phase/modulation with the map's stamp and frame within "
                          f'{timeout:.3f} s (the last: stamp {last_key[0]} ns, '
                          f'frame {last_key[1]!r})')
        try:
            return image_to_array(msg, accept=('32FC1',)), ''
        except ValueError as exc:
            return None, f'phase/modulation refused: {exc}'


def main(args=None):
    """Run the feature_extractor (exit status: 0, or 2 for a refused start-up parameter)."""
    return run_node(FeatureExtractor, args, name='feature_extractor')


if __name__ == '__main__':
    raise SystemExit(main())
