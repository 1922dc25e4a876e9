"""The feature_extractor node: phase map in, cylinder axis, seam centre and servo features out.

Subscribes:
    phase/map (sensor_msgs/Image 32FC1, U_p in projector px, NaN invalid; reliable, depth 2);
    from a phase_decoder composed in the same process (same rclpy Context) the map comes
    in-process without a copy (`slvs_phase.nodes.intra_process`), and its middleware twin,
    if any, is dropped
    camera/camera_info, projector/camera_info (sensor_msgs/CameraInfo; reliable, transient
    local) unless `calibration_file` is set; the projector convention is
    slvs_phase.calibration.rig_to_camera_info_fields.
    phase/modulation (sensor_msgs/Image 32FC1, the decoder's B'; reliable), for the
    sub-pixel seam (`seam_modulation`); a composed decoder hands its modulation over with
    the map instead, and this subscription is registered in-process too
    (`intra_process`, also_middleware), so that the decoder builds no modulation Image for
    it.

Publishes (stamps carried from the phase map):
    features/axis (slvs_msgs/CylinderAxis), features/seam (slvs_msgs/SeamCenter),
    features (slvs_msgs/ServoFeatures), features/markers (visualization_msgs/MarkerArray).

The region of interest route (`use_roi`, issue 15): the phase_decoder's crop around the pipe
comes on phase/roi/map and phase/roi/modulation (sensor_msgs/Image 32FC1; reliable), with
phase/roi/camera_info (sensor_msgs/CameraInfo: the full image size and the crop in `roi`,
REP 104; paired by stamp and frame_id), or in-process from a composed decoder. The
extraction runs on the crop with the camera's principal point shifted by the crop's
offsets and the full image's sampling strides (`slvs_phase.roi`), so it gives the features
of the full map. A crop whose inner edge (one that is not the image border) shows the lit
pipe is not used, nor one on which the features come out invalid (the ROI may have lost
the pipe): the node asks for the full map on phase/roi/request (std_msgs/Header:
the map's stamp and frame_id) and extracts on it when it comes (at most
`roi_fallback_wait`; else invalid features). After each map of the route it publishes
features/footprint (sensor_msgs/CameraInfo, roi = the pipe's lit extent in full-frame px,
all zero when the features are invalid: the decoder sends the next map in full). Maps on
phase/map are still taken (other sources, bags), as full images; a map taken on one route
is not taken again from the other.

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
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from slvs_msgs.msg import CylinderAxis, SeamCenter, ServoFeatures
# (flake8 google order, slvs_phase counted as third party: one alphabetical block)
from slvs_phase.calibration import load_rig, rig_from_camera_info_fields
from slvs_phase.extraction import extract, ExtractionParams, rig_geometry
from slvs_phase.extraction_backend import backend as extraction_backend
from slvs_phase.generatrix import pipe_runs
from slvs_phase.nodes import intra_process
from slvs_phase.parameters import param
from slvs_phase.roi import (
    around_principal_point, Crop, crop_rig, footprint_of_runs, full_frame_sampling,
    pipe_at_crop_edge)
from slvs_phase.ros.conversions import (
    array_to_features, camera_info_to_crop, crop_to_camera_info, cylinder_axis_msg,
    image_to_array, ns_to_stamp, seam_center_msg)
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
    use_roi: bool = param(
        True, "take the decoder's crop around the pipe (phase/roi/*) and publish "
        'features/footprint; false: phase/map only', read_only=True)
    roi_fallback_wait: float = param(
        0.5, 'longest wait for the full map after a crop that cuts the pipe (then invalid '
        'features); also for the phase/roi/camera_info of a map', 's', lo=0.0, hi=5.0)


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
        self._awaiting = None       # (stamp_ns, frame_id, header, deadline, why): see _cut
        self._worker = threading.Thread(target=self._work, name='feature_extractor',
                                        daemon=True)
        self._worker.start()
        self._map_sub = self.create_subscription(
            Image, 'phase/map', self._on_map,
            QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        use_roi = self._node_params.use_roi
        self._modulation = ModulationPairing()
        self._mod_sub = self._mod_local = None
        if self._node_params.seam_modulation:
            self._mod_sub = self.create_subscription(
                Image, 'phase/modulation', self._on_modulation,
                QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
            # the map's LocalImage carries the modulation: registered only to be counted
            self._mod_local = intra_process.subscribe(
                self.context, self._mod_sub.topic_name, lambda item: None,
                also_middleware=True, tag='roi' if use_roi else '')
        self.seam_fallback = ''     # the last reason the binary seam stood (for tests, logs)
        self._fallbacks_logged = set()
        self._edges_logged = False
        self._local_seen = intra_process.SeenStamps()   # taken on the ROI route / locally
        self._full_seen = intra_process.SeenStamps()    # taken from phase/map (middleware)
        self._roi_keys = collections.deque(maxlen=8)   # (stamp_ns, frame_id) of ROI maps
        self._local_sub = intra_process.subscribe(
            self.context, self._map_sub.topic_name, self._on_local_map,
            also_middleware=True, tag='roi' if use_roi else '')
        self.roi_stats = collections.Counter()  # maps per route: 'crop', 'full', 'fallback'
        self._roi_local = self._roi_mod_local = None
        if use_roi:
            reliable2 = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
            reliable4 = QoSProfile(depth=4, reliability=ReliabilityPolicy.RELIABLE)
            self._pub_footprint = self.create_publisher(CameraInfo, 'features/footprint',
                                                        reliable2)
            self._pub_request = self.create_publisher(Header, 'phase/roi/request', reliable4)
            self._crops = CropPairing()
            self._roi_modulation = ModulationPairing(topic='phase/roi/modulation')
            self.create_subscription(CameraInfo, 'phase/roi/camera_info', self._on_roi_info,
                                     reliable4)
            roi_sub = self.create_subscription(Image, 'phase/roi/map', self._on_roi_map,
                                               reliable2)
            self._roi_local = intra_process.subscribe(
                self.context, roi_sub.topic_name, self._on_local_roi_map, also_middleware=True)
            if self._node_params.seam_modulation:
                mod_sub = self.create_subscription(
                    Image, 'phase/roi/modulation', self._on_roi_modulation, reliable2)
                self._roi_mod_local = intra_process.subscribe(
                    self.context, mod_sub.topic_name, lambda item: None,
                    also_middleware=True)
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
            return              # the twin of a map already taken in-process or as a crop
        self._full_seen.add(stamp_ns, msg.header.frame_id)
        self._enqueue(('full', msg))

    def _on_roi_info(self, msg):
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self._crops.add(stamp_ns, msg.header.frame_id, msg)

    def _on_roi_map(self, msg):
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        if not self._is_awaited(stamp_ns, msg.header.frame_id) and \
                self._full_seen.take(stamp_ns, msg.header.frame_id):
            return              # taken from phase/map already
        self._local_seen.add(stamp_ns, msg.header.frame_id)
        self._roi_keys.append((stamp_ns, msg.header.frame_id))
        self._enqueue(('roi', msg))

    def _on_roi_modulation(self, msg):
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self._roi_modulation.add(stamp_ns, msg.header.frame_id, msg)

    def _on_local_roi_map(self, item):
        self._local_seen.add(item.stamp_ns, item.frame_id)
        self._roi_keys.append((int(item.stamp_ns), str(item.frame_id)))
        self._enqueue(('roi', item))

    def _is_awaited(self, stamp_ns, frame_id):
        with self._cond:
            a = self._awaiting
            return a is not None and (a[0], a[1]) == (int(stamp_ns), str(frame_id))

    def _on_modulation(self, msg):
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self._modulation.add(stamp_ns, msg.header.frame_id, msg)

    def _on_local_map(self, item):
        if (int(item.stamp_ns), str(item.frame_id)) in self._roi_keys:
            return              # the full map of a crop already taken (a composed decoder)
        self._local_seen.add(item.stamp_ns, item.frame_id)
        self._enqueue(('full', item))

    def _enqueue(self, item):
        with self._cond:
            self._queue.append(item)  # drops the oldest unprocessed map
            self._cond.notify()

    def _work(self):
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    if self._awaiting is None:
                        self._cond.wait()
                        continue
                    left = self._awaiting[3] - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                if self._stop:
                    return
                item = self._queue.popleft() if self._queue else None
                expired = None
                if item is None:        # the full map asked for did not come in time
                    expired, self._awaiting = self._awaiting, None
            try:
                if expired is not None:
                    self._answer_awaited(expired, 'no full map came within roi_fallback_wait')
                else:
                    self._process(*item)
            except Exception as exc:  # a bad frame must never kill the node
                self.get_logger().error(f'feature extraction failed: {exc!r}')

    def _answer_awaited(self, awaited, why):
        """Invalid features for a map whose crop cut the pipe and whose full map never came."""
        with self._lock:
            rig, params = self._rig, self._params
        _, frame_id, header, _, cut = awaited
        self.roi_stats['fallback_lost'] += 1
        self._publish_invalid(header, frame_id or (rig.camera_frame if rig else ''),
                              f'{cut}; {why}', params)

    def _cut(self, header, stamp_ns, reason, wait):
        """The crop of this map cuts the pipe: ask for the full map and wait for it."""
        self.roi_stats['fallback'] += 1
        self.get_logger().info(f'ROI fallback to the full map: {reason}',
                               throttle_duration_sec=5.0)
        with self._cond:
            self._awaiting = (int(stamp_ns), header.frame_id, header,
                              time.monotonic() + wait, f'ROI crop refused ({reason})')
        self._pub_request.publish(Header(stamp=header.stamp, frame_id=header.frame_id))

    def _roi_input(self, route, msg, header, stamp_ns, up, rig, node_params):
        """(crop or None, refusal reason): the crop a map of `route` is, '' when usable."""
        full = Crop.full(rig.camera.width, rig.camera.height)
        if route != 'roi':
            return full, ''
        if isinstance(msg, intra_process.LocalImage):
            crop = msg.crop or full
        else:
            crop, why = self._crops.take(stamp_ns, header.frame_id,
                                         node_params.roi_fallback_wait)
            if crop is None:
                if up.shape != (full.height, full.width):
                    return None, f'a phase/roi/map without its crop description ({why})'
                crop = full
        if up.shape != (crop.height, crop.width):
            return None, (f'the cropped map is {up.shape[1]} x {up.shape[0]} but its crop '
                          f'{crop.width} x {crop.height}')
        if crop.is_full:
            return crop, ''
        return crop, pipe_at_crop_edge(up, crop)

    def _process(self, route, msg):
        with self._lock:
            rig, params, node_params = self._rig, self._params, self._node_params
        if isinstance(msg, intra_process.LocalImage):
            header = Header(frame_id=msg.frame_id)
            ns_to_stamp(msg.stamp_ns, header.stamp)
        else:
            header = msg.header
        stamp_ns = header.stamp.sec * 10**9 + header.stamp.nanosec
        with self._cond:
            awaited, self._awaiting = self._awaiting, None
        if awaited is not None and (awaited[0], awaited[1]) != (stamp_ns, header.frame_id):
            self._answer_awaited(awaited, 'a newer map came first')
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
        crop, refused = self._roi_input(route, msg, header, stamp_ns, up, rig, node_params)
        if refused:
            if awaited is None or (awaited[0], awaited[1]) != (stamp_ns, header.frame_id):
                self._cut(header, stamp_ns, refused, node_params.roi_fallback_wait)
            else:           # the re-sent map is refused too: answer it
                self._publish_invalid(header, frame_id, f'ROI crop refused ({refused})',
                                      params)
            return
        rig_e, params_e = rig, params
        if not crop.is_full:
            try:
                rig_e = crop_rig(rig, crop)
                rig_geometry(rig_e)
            except ValueError as exc:
                self._cut(header, stamp_ns, f'no calibration for the crop: {exc}',
                          node_params.roi_fallback_wait)
                return
            params_e = full_frame_sampling(params, crop.full_width)
        if route == 'roi':
            self.roi_stats['crop' if not crop.is_full else 'full'] += 1
        modulation, why = None, ['']
        if node_params.seam_modulation:
            if isinstance(msg, intra_process.LocalImage):
                modulation = msg.modulation
                why[0] = '' if modulation is not None else \
                    'the in-process phase map came without its modulation'
            else:
                pairing = self._roi_modulation if route == 'roi' else self._modulation

                def modulation():
                    mod, why[0] = pairing.take(
                        stamp_ns, header.frame_id, node_params.seam_modulation_wait)
                    return mod
        res = extract(up, rig_e, params_e, modulation=modulation)
        if not res.valid and not crop.is_full:
            # the ROI may have lost the pipe: the full map decides (its answer is the one)
            self._cut(header, stamp_ns, f'invalid features on the crop: {res.reason}',
                      node_params.roi_fallback_wait)
            return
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
        if route == 'roi':
            self._publish_footprint(header, stamp_ns, up, crop, res, params_e, rig)

    def _publish_footprint(self, header, stamp_ns, up, crop, res, params, rig):
        """features/footprint: the pipe's lit extent in this map (none if invalid features)."""
        fp = None
        if res.valid:
            step = 4
            be = extraction_backend(params.backend)
            # as many kernel threads as the extraction: a parallel launch outside
            # extract's own setting waited for the decoder's (composed) and its cores
            with be.threads(params.threads):
                runs = pipe_runs(np.ascontiguousarray(up), step, params.generatrix.close_px,
                                 min_run_px=max(3, crop.full_width // 50), backend=be)
            fp = around_principal_point(footprint_of_runs(runs, crop, step),
                                        rig.camera.cx, rig.camera.cy)
        msg = crop_to_camera_info(fp or Crop.full(crop.full_width, crop.full_height),
                                  stamp_ns, header.frame_id)
        self._pub_footprint.publish(msg)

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
        for sub in (self._local_sub, self._mod_local, self._roi_local, self._roi_mod_local):
            if sub is not None:
                sub.close()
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

    def __init__(self, size=4, topic='phase/modulation'):
        self._msgs = collections.OrderedDict()
        self._size = size
        self._topic = topic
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
                return None, (f'no {self._topic} message since {self.MAX_MISSES} maps '
                              f'(not waiting for it until one comes)')
            if last_key is None:
                return None, f'no {self._topic} message received'
            return None, (f"no {self._topic} with the map's stamp and frame within "
                          f'{timeout:.3f} s (the last: stamp {last_key[0]} ns, '
                          f'frame {last_key[1]!r})')
        return self._convert(msg)

    def _convert(self, msg):
        try:
            return image_to_array(msg, accept=('32FC1',)), ''
        except ValueError as exc:
            return None, f'{self._topic} refused: {exc}'


class CropPairing(ModulationPairing):
    """The last few phase/roi/camera_info messages by (stamp_ns, frame_id), as Crops."""

    def __init__(self, size=4):
        super().__init__(size, topic='phase/roi/camera_info')

    def _convert(self, msg):
        try:
            return camera_info_to_crop(msg), ''
        except (TypeError, ValueError) as exc:
            return None, f'{self._topic} refused: {exc}'


def main(args=None):
    """Run the feature_extractor (exit status: 0, or 2 for a refused start-up parameter)."""
    return run_node(FeatureExtractor, args, name='feature_extractor')


if __name__ == '__main__':
    raise SystemExit(main())
