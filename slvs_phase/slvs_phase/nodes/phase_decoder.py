"""The phase_decoder node: fringe frames in, projector-column map U_p out.

Interfaces (relative to the node's namespace, /slvs by default):
- 'fringe/frames' (slvs_msgs/FringeFrame, in; reliable, depth >= queue_depth). The pattern
  set comes from the frames' metadata (group_periods_px, group_steps, pattern.width_px /
  height_px); images mono8 or mono16. Only fringe sets of projector columns are decoded:
  a frame with kind != KIND_FRINGE (a calibration view) or pattern.direction !=
  DIRECTION_COLUMNS is ignored (counted in frames_ignored, one log line per sequence).
- 'phase/map' (sensor_msgs/Image 32FC1, out; reliable, depth 2): U_p in projector pixels,
  NaN where invalid; stamp = the last exposure, frame_id = the frames' (camera optical).
  A feature_extractor composed in the same process (same rclpy Context) gets the map
  in-process, without a copy (`slvs_phase.nodes.intra_process`); the middleware carries it
  only to subscribers elsewhere.
- 'phase/modulation' (sensor_msgs/Image 32FC1, out; reliable, depth 2): B' of the finest
  group, DN; same header. Converted and published only while someone subscribes (a
  composed feature_extractor gets it with the map, in-process, and is not counted).
- 'phase/diagnostics' (diagnostic_msgs/DiagnosticArray, out; reliable): after every map
  (OK: valid fraction, decode time, region of interest, ...) and every dropped sequence
  (ERROR with the reason).

The region of interest route (issue 15), the critical path to a feature_extractor:
- 'phase/roi/camera_info' (sensor_msgs/CameraInfo, out; reliable, depth 4), then
  'phase/roi/map' and 'phase/roi/modulation' (sensor_msgs/Image 32FC1, out; reliable,
  depth 2): the map and modulation cropped to the pipe's footprint in the last map with
  valid features plus `roi_margin` px, published before the full map. The camera_info
  (same header) describes the crop the REP 104 way: width / height of the full image, `roi`
  the crop (all zero: the full image), no calibration (the extractor shifts its own
  intrinsics by the offsets). Without a valid footprint (at start, after invalid
  features) the route carries the full image. A composed extractor gets the crop
  in-process (`intra_process.LocalImage.crop`). Published only while someone subscribes.
- 'features/footprint' (sensor_msgs/CameraInfo, in; reliable): the extractor's pipe
  footprint (`roi`, full-frame px; all zero: none, the full image next) after each map.
- 'phase/roi/request' (std_msgs/Header, in; reliable): a map (by stamp and frame_id) the
  extractor wants again in full, because its crop cut the pipe: the decoder re-sends it,
  uncropped, on phase/roi/* (the last few maps are kept).
- phase/map and phase/modulation stay the full images for users, published after the crop,
  and only to subscribers other than extractors fed by the ROI route (the nodes that
  publish features/footprint keep phase/map only for maps of other sources).

Each frame is folded into running sums as it arrives (slvs_phase.decode_sequence and
slvs_phase.decode), on a worker thread fed by a bounded drop-oldest queue; the map is ready
one frame after the last exposure. A broken sequence (missing, duplicate, out-of-order,
mismatched frame, unreadable image) is dropped whole with a diagnostic: nothing is
published on phase/map for it.

HDR captures (FringeFrame.exposure_count > 1: one sequence per exposure, consecutive
sequence ids) give ONE map: every exposure is decoded as it streams in, and after the
last one the maps are fused per pixel by the highest unsaturated modulation
(slvs_phase.hdr); stamp = the last exposure's; phase/modulation in DN of the last
exposure (each pixel's B' x exposure_last / its exposure). A broken member drops the whole
capture with a diagnostic (cause 'hdr').

Parameters: `PARAMETER_CLASSES` (DecoderParams and PhaseDecoderNodeParams); the table in
the package README ("Phase decoding") is generated from them.
"""

from collections import deque
from dataclasses import dataclass
import threading

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from sensor_msgs.msg import CameraInfo, Image
from slvs_msgs.msg import FringeFrame, FringePattern

from slvs_phase.decode import DecoderParams, kernels_available
from slvs_phase.decode_sequence import CaptureAssembler, FrameMeta, SequenceAssembler
from slvs_phase.nodes import intra_process
from slvs_phase.parameters import param
from slvs_phase.roi import predict_crop
from slvs_phase.ros.conversions import (
    array_to_image, camera_info_to_crop, crop_to_camera_info, image_to_array, stamp_to_ns)
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters
from std_msgs.msg import Header


@dataclass(frozen=True)
class PhaseDecoderNodeParams:
    """The phase_decoder's parameters that belong to no core (the rest: DecoderParams)."""

    sequence_timeout: float = param(
        5.0, 'drop a sequence in progress when no frame came for this long (0: never)', 's',
        lo=0.0, hi=3600.0)
    publish_modulation: bool = param(True, 'publish phase/modulation')
    queue_depth: int = param(
        64, 'frames buffered between the subscription and the decoder (drop oldest); also '
        'the subscription depth', lo=1, hi=4096, read_only=True)
    roi_margin: int = param(
        32, "pixels added on every side of the pipe's footprint (features/footprint) for the "
        'crop on phase/roi/*; 0: phase/roi/* carry the full image', 'px', lo=0, hi=16384)


#: the parameter classes of this node, in declaration order (README table, YAML tests)
PARAMETER_CLASSES = (DecoderParams, PhaseDecoderNodeParams)


def _meta(msg):
    p = msg.pattern
    return FrameMeta(sequence_id=int(msg.sequence_id), index=int(msg.index),
                     count=int(msg.count), group=int(p.group), period_px=float(p.period_px),
                     steps=int(p.steps), step=int(p.step), width_px=int(p.width_px),
                     height_px=int(p.height_px),
                     group_periods_px=tuple(float(v) for v in msg.group_periods_px),
                     group_steps=tuple(int(v) for v in msg.group_steps),
                     stamp_sec=int(msg.header.stamp.sec),
                     stamp_nanosec=int(msg.header.stamp.nanosec),
                     frame_id=str(msg.header.frame_id),
                     exposure_time=float(msg.exposure_time),
                     exposure_index=int(msg.exposure_index),
                     # 0: a driver that predates HDR, one exposure
                     exposure_count=max(1, int(msg.exposure_count)))


def _image(msg):
    """The frame's pixels as a (H, W) uint8 / uint16 view of the message buffer."""
    return image_to_array(msg.image, accept=('mono8', 'mono16'))


class PhaseDecoder(Node):
    """phase_decoder: see the module docstring and the package README."""

    def __init__(self, **kwargs):
        super().__init__('phase_decoder', namespace='slvs', **kwargs)
        self._cond = threading.Condition()
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES,
                                         on_change=self._on_parameters_changed)
        self._values = self.parameters.values
        self._assembler = SequenceAssembler(
            self.parameters.build(DecoderParams),
            stamp_clock=lambda: self.get_clock().now().nanoseconds)
        self._captures = CaptureAssembler()

        depth = int(self._values['queue_depth'])
        reliable_in = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(depth, 50),
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.VOLATILE)
        self._map_pub = self.create_publisher(
            Image, 'phase/map', QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                                           reliability=ReliabilityPolicy.RELIABLE))
        # reliable like the map: the extractor's sub-pixel seam needs the modulation of the
        # same stamp, and a lost one (best effort, a 1.3 MB image over UDP under load) left
        # it the row-quantised seam, around which the servo hunted
        self._mod_pub = self.create_publisher(
            Image, 'phase/modulation', QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                                                  reliability=ReliabilityPolicy.RELIABLE))
        self._diag_pub = self.create_publisher(
            DiagnosticArray, 'phase/diagnostics',
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        roi_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                             reliability=ReliabilityPolicy.RELIABLE)
        self._roi_info_pub = self.create_publisher(
            CameraInfo, 'phase/roi/camera_info',
            QoSProfile(depth=4, reliability=ReliabilityPolicy.RELIABLE))
        self._roi_map_pub = self.create_publisher(Image, 'phase/roi/map', roi_qos)
        self._roi_mod_pub = self.create_publisher(Image, 'phase/roi/modulation', roi_qos)
        self._footprint = None          # the extractor's last footprint (Crop) or None
        self._recent = deque(maxlen=3)  # (stamp_ns, frame_id, result) for full re-sends
        self.create_subscription(CameraInfo, 'features/footprint', self._on_footprint,
                                 QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        self.create_subscription(Header, 'phase/roi/request', self._on_roi_request,
                                 QoSProfile(depth=4, reliability=ReliabilityPolicy.RELIABLE))
        self._footprint_topic = self.resolve_topic_name('features/footprint')

        self._queue = deque(maxlen=depth)
        self._stop = False
        self._ignored_sequence = None
        self._counts = {'published': 0, 'dropped': 0, 'frames_ignored': 0, 'queue_overflows': 0}
        self._worker = threading.Thread(target=self._work, name='phase_decoder', daemon=True)
        self._warm = None
        if self._values['backend'] != 'numpy' and kernels_available():
            # compile / load the numba kernels off the executor; the worker's first decode
            # waits on the kernel lock if frames come before this is done
            from slvs_phase import decode_kernels
            self._warm = threading.Thread(target=decode_kernels.warm_up, daemon=True,
                                          name='phase_decoder_warm_up')
            self._warm.start()
        self._worker.start()
        self._sub = self.create_subscription(FringeFrame, 'fringe/frames', self._on_frame,
                                             reliable_in)
        self.get_logger().info(
            f'decoding fringe/frames -> phase/map (backend {self._values["backend"]}, '
            f'queue {depth})')

    # -- parameters --------------------------------------------------------------------

    def _on_parameters_changed(self, changed):
        with self._cond:
            self._values = self.parameters.values
            self._assembler.set_params(self.parameters.build(DecoderParams))

    # -- region of interest ---------------------------------------------------------------

    def _on_footprint(self, msg):
        try:
            crop = camera_info_to_crop(msg)
        except (TypeError, ValueError) as exc:
            self.get_logger().warning(f'features/footprint refused: {exc}',
                                      throttle_duration_sec=5.0)
            crop = None
        with self._cond:
            self._footprint = None if crop is None or crop.is_full else crop

    def _on_roi_request(self, msg):
        try:
            key = (stamp_to_ns(msg.stamp), str(msg.frame_id))
        except ValueError:
            return
        with self._cond:
            hit = next((r for s, f, r in self._recent if (s, f) == key), None)
        if hit is None:
            self.get_logger().warning(
                f'phase/roi/request for a map no longer kept (stamp {key[0]} ns)',
                throttle_duration_sec=5.0)
            return
        h, w = hit.up.shape
        self._publish_roi(key[0], key[1], hit, predict_crop(None, 0, w, h))

    def _publish_roi(self, stamp_ns, frame_id, r, crop):
        """The crop of map `r` on phase/roi/* (in-process first, then the middleware)."""
        rows, cols = crop.slices
        up, mod = r.up[rows, cols], r.modulation[rows, cols]
        _, errors = intra_process.deliver(
            self.context, self._roi_map_pub.topic_name,
            intra_process.LocalImage(stamp_ns, frame_id, up, mod, crop))
        for exc in errors:
            self.get_logger().error(f'in-process phase/roi/map subscriber failed: {exc!r}')
        if intra_process.middleware_subscribers(self._roi_map_pub, self.context) > 0:
            self._roi_info_pub.publish(crop_to_camera_info(crop, stamp_ns, frame_id))
            self._roi_map_pub.publish(array_to_image(np.asarray(up, np.float32), stamp_ns,
                                                     frame_id, encoding='32FC1'))
            if intra_process.middleware_subscribers(self._roi_mod_pub, self.context) > 0:
                self._roi_mod_pub.publish(array_to_image(
                    np.asarray(mod, np.float32), stamp_ns, frame_id, encoding='32FC1'))

    def _user_subscribers(self, pub):
        """Middleware subscribers of `pub`'s full image other than ROI-fed extractors."""
        n = intra_process.middleware_subscribers(pub, self.context)
        if n == 0:
            return 0
        roi_nodes = {(i.node_namespace, i.node_name)
                     for i in self.get_publishers_info_by_topic(self._footprint_topic)}
        if not roi_nodes:
            return n
        # local twins of subscribers that are not ROI-fed (those are left out by name)
        _, local_mw = intra_process.local_count(self.context, pub.topic_name)
        _, local_roi = intra_process.local_count(self.context, pub.topic_name, tag='roi')
        others = sum(1 for i in self.get_subscriptions_info_by_topic(pub.topic_name)
                     if (i.node_namespace, i.node_name) not in roi_nodes)
        return max(0, others - (local_mw - local_roi))

    # -- executor side: enqueue only ---------------------------------------------------

    def _on_frame(self, msg):
        with self._cond:
            if len(self._queue) == self._queue.maxlen:
                self._counts['queue_overflows'] += 1
                self.get_logger().warning(
                    'decoder queue full: the oldest frame is dropped (its sequence will be '
                    'dropped as incomplete)', throttle_duration_sec=2.0)
            self._queue.append(msg)
            self._cond.notify()

    # -- worker ------------------------------------------------------------------------

    def _work(self):
        while True:
            with self._cond:
                timeout = float(self._values['sequence_timeout'])
                wait = min(timeout, 0.5) if timeout > 0 else 0.5
                if not self._queue and not self._stop:
                    self._cond.wait(wait)
                if self._stop:
                    return
                msg = self._queue.popleft() if self._queue else None
            try:
                if msg is None:
                    events = self._assembler.expire(timeout) if timeout > 0 else []
                    events = self._captures.feed(events)
                    events += self._captures.expire(timeout) if timeout > 0 else []
                else:
                    events = self._captures.feed(self._handle(msg))
                for ev in events:
                    self._emit(ev)
            except Exception as e:  # noqa: B902 - the worker must survive any bad frame
                self.get_logger().error(f'phase decoder worker: {type(e).__name__}: {e}')

    def _not_decoded(self, msg):
        """Why the decoder ignores this frame ('' when it decodes it)."""
        kind, direction = int(msg.kind), int(msg.pattern.direction)
        if kind == FringeFrame.KIND_FRINGE and direction == FringePattern.DIRECTION_COLUMNS:
            return ''
        if kind == FringeFrame.KIND_CALIBRATION:
            return 'it is a calibration view (FringeFrame.kind KIND_CALIBRATION)'
        if kind != FringeFrame.KIND_FRINGE:
            return f'FringeFrame.kind {kind} is unknown'
        names = {FringePattern.DIRECTION_ROWS: 'rows', FringePattern.DIRECTION_FLAT: 'flat'}
        return (f'its pattern direction is {names.get(direction, direction)}; the decoder '
                f'decodes column fringe sets only')

    def _handle(self, msg):
        why = self._not_decoded(msg)
        if why:
            self._counts['frames_ignored'] += 1
            sid = int(msg.sequence_id)
            if sid != self._ignored_sequence:
                self._ignored_sequence = sid
                self.get_logger().info(f'sequence {sid} ignored: {why}')
            return []
        meta = _meta(msg)
        try:
            image = _image(msg)
            error = None
        except (TypeError, ValueError) as e:
            image, error = None, str(e)
        return self._assembler.add(meta, image, error)

    def _emit(self, ev):
        if ev.kind == 'map':
            self._publish_map(ev)
        elif ev.kind == 'dropped':
            self._counts['dropped'] += 1
            self.get_logger().warning(ev.reason)
            self._publish_diagnostics(ev)
        else:
            self._counts['frames_ignored'] += 1
            self.get_logger().warning(ev.reason, throttle_duration_sec=2.0)

    def _image_msg(self, ev, array2d):
        return array_to_image(np.asarray(array2d, np.float32), int(ev.stamp_ns), ev.frame_id,
                              encoding='32FC1')

    def _publish_map(self, ev):
        r = ev.result
        stamp_ns = int(ev.stamp_ns)
        h, w = r.up.shape
        with self._cond:
            footprint, margin = self._footprint, int(self._values['roi_margin'])
            self._recent.append((stamp_ns, ev.frame_id, r))
        crop = predict_crop(footprint, margin, w, h)
        ev.crop = crop
        # the critical path first: the crop for the extractor, in-process, then middleware
        if intra_process.local_count(self.context, self._roi_map_pub.topic_name)[0] > 0 or \
                self._roi_map_pub.get_subscription_count() > 0:
            self._publish_roi(stamp_ns, ev.frame_id, r, crop)
        # then the full images for users (local subscribers first, then the middleware)
        _, errors = intra_process.deliver(
            self.context, self._map_pub.topic_name,
            intra_process.LocalImage(stamp_ns, ev.frame_id, r.up, r.modulation))
        for exc in errors:
            self.get_logger().error(f'in-process phase/map subscriber failed: {exc!r}')
        map_out = self._user_subscribers(self._map_pub) > 0
        if map_out:
            self._map_pub.publish(self._image_msg(ev, r.up))
        # an ROI-fed extractor takes whichever of phase/roi/map and phase/map comes first:
        # when the full map goes out (a user, a recorder subscribes) it needs the modulation
        # too, or its seam falls back to the row-quantised binary one
        if self._values['publish_modulation'] and (
                self._user_subscribers(self._mod_pub) > 0 or (
                    map_out and intra_process.middleware_subscribers(
                        self._mod_pub, self.context) > 0)):
            self._mod_pub.publish(self._image_msg(ev, r.modulation))
        self._counts['published'] += 1
        self._publish_diagnostics(ev)

    def _publish_diagnostics(self, ev):
        st = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: decode',
                              hardware_id='')
        values = {'sequence_id': ev.sequence_id}
        if ev.kind == 'map':
            r = ev.result
            st.level = DiagnosticStatus.OK
            st.message = f'map published: {100 * r.valid_fraction:.1f} % valid'
            values.update(valid_fraction=f'{r.valid_fraction:.6f}', valid_pixels=r.n_valid,
                          low_modulation_pixels=r.n_low_modulation,
                          order_inconsistent_pixels=r.n_order_inconsistent,
                          saturated_pixels=r.n_saturated,
                          decode_time_ms=f'{1e3 * ev.finish_time:.3f}',
                          frame_time_ms=f'{1e3 * ev.frame_time:.3f}',
                          thresholds_dn=' '.join(f'{t:.2f}' for t in r.thresholds_dn),
                          width=r.up.shape[1], height=r.up.shape[0],
                          exposure_time_s=f'{ev.exposure_time:.6g}',
                          exposure_count=ev.exposure_count)
            if ev.exposure_pixels:
                values['exposure_pixels'] = ' '.join(str(c) for c in ev.exposure_pixels)
            crop = ev.crop
            if crop is not None:
                # x_offset y_offset width height of the phase/roi/* crop, px
                values['roi'] = (f'{crop.x_offset} {crop.y_offset} {crop.width} '
                                 f'{crop.height}')
        else:
            st.level = DiagnosticStatus.ERROR
            st.message = ev.reason
        values.update({f'sequences_{k}' if k in ('published', 'dropped') else k: v
                       for k, v in self._counts.items()})
        values.update({f'dropped_{k}': v for k, v in self._assembler.drop_counts.items()})
        values['dropped_hdr'] = self._captures.dropped
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self._diag_pub.publish(arr)

    def destroy_node(self):
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._worker.is_alive():
            self._worker.join(5.0)
        if self._warm is not None and self._warm.is_alive():
            self._warm.join(30.0)
        return super().destroy_node()


def main(args=None):
    """Run the phase_decoder (exit status: 0, or 2 for a refused start-up parameter)."""
    return run_node(PhaseDecoder, args, name='phase_decoder')


if __name__ == '__main__':
    raise SystemExit(main())
