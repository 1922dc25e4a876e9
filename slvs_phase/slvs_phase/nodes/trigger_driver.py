"""The trigger_driver node: captures fringe sequences and publishes them on fringe/frames.

For every pattern of the set it shows the pattern, waits the settling delay, triggers or
awaits the camera frame, and, once the whole sequence is in, publishes one
slvs_msgs/FringeFrame per pattern (reliable, depth >= the sequence length). A sequence that
was aborted (a frame missing after its retries, a device fault, the deadline) is never
published. Work happens in slvs_phase.acquisition (sequencer, worker, backends); this node
declares the parameters, builds the backends, converts messages.

Interfaces (relative to the node's namespace, /slvs by default):
- service 'capture' (slvs_msgs/Capture): capture one sequence; returns once it is published
  (success, sequence_id, frames) or failed (message).
- 'fringe/frames' (slvs_msgs/FringeFrame, out).
- 'trigger_driver/diagnostics' (diagnostic_msgs/DiagnosticArray): after every sequence,
  OK or ERROR with the abort message, counts of published / aborted sequences and retries.
- backend 'sim' only: 'projector/pattern' (slvs_msgs/PatternRequest, out) and
  'camera/image_raw' (sensor_msgs/Image, in), answered by sim_camera with the request's
  stamp.

Parameters: see the package README ("Trigger driver and backends") and
config/trigger_driver.yaml.
"""

import array
import math
import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from slvs_msgs.msg import FringeFrame, FringePattern, PatternRequest
from slvs_msgs.srv import Capture

from slvs_phase.acquisition.base import DeviceError, Projector
from slvs_phase.acquisition.sequencer import SequencerConfig
from slvs_phase.acquisition.sim_backend import SimRig
from slvs_phase.acquisition.worker import CaptureWorker, Settings
from slvs_phase.image_conversions import image_to_array
from slvs_phase.patterns import (
    dual_frequency, PROJECTOR_HEIGHT, PROJECTOR_WIDTH, triple_frequency)

BACKENDS = ('sim', 'files', 'genicam')
PROJECTORS = ('none', 'window', 'lightcrafter')
MODES = ('on_demand', 'free_running')
MIN_QUEUE_DEPTH = 50


def _ns_to_time(ns, msg):
    msg.sec, msg.nanosec = divmod(int(ns), 10**9)
    return msg


def _time_to_ns(t):
    return int(t.sec) * 10**9 + int(t.nanosec)


def build_pattern_set(frequencies, steps, fringes, width, height):
    """The PatternSet of the pattern.* parameters (ValueError naming what is wrong)."""
    steps = [int(s) for s in steps]
    fringes = [float(f) for f in fringes]
    if frequencies not in (2, 3):
        raise ValueError(f'pattern.frequencies must be 2 or 3, got {frequencies}')
    if len(steps) not in (1, frequencies):
        raise ValueError(f'pattern.steps needs 1 or {frequencies} values (phase steps per '
                         f'group), got {len(steps)}')
    if len(fringes) != frequencies - 1:
        raise ValueError(f'pattern.fringes needs {frequencies - 1} value(s) (fringes across '
                         f'the projector width per non-unit group), got {len(fringes)}')
    steps = steps * frequencies if len(steps) == 1 else steps
    if any(not (math.isfinite(f) and f >= 1) for f in fringes):
        raise ValueError(f'pattern.fringes must be >= 1 fringe, got {fringes}')
    if frequencies == 2:
        return dual_frequency(steps[0], fringes[0], width, height, high_steps=steps[1])
    return triple_frequency(tuple(steps), tuple(fringes), width, height)


class _NoProjector(Projector):
    """For a camera without projector control (patterns shown by something else)."""

    def show(self, pattern):
        pass


def _desc(text, read_only=False, lo=None, hi=None, integer=False):
    d = ParameterDescriptor(description=text, read_only=read_only)
    if lo is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    return d


#: name -> (default, descriptor); read-only ones configure devices at start-up
PARAMETERS = {
    'backend': ('sim', _desc('camera/projector backend: sim, files or genicam', read_only=True)),
    'projector': ('none', _desc(
        'projector with the genicam backend: none, window or lightcrafter', read_only=True)),
    'mode': ('on_demand', _desc('on_demand (capture service) or free_running', read_only=True)),
    'free_running.period': (0.0, _desc(
        'free running: shortest time between sequence starts, s', lo=0.0, hi=3600.0)),
    'frame_id': ('camera_optical_frame', _desc('frame_id of the fringe frames')),
    'projector_frame_id': ('projector_optical_frame', _desc(
        'frame_id of the pattern requests (sim)')),
    'pattern.frequencies': (2, _desc(
        'frequency groups: 2 (dual) or 3 (triple)', lo=2, hi=3, integer=True)),
    'pattern.steps': ([10], _desc(
        'phase steps per group (one value for all groups, or one per group)')),
    'pattern.fringes': ([16.0], _desc(
        'fringes across the projector width of each non-unit group (frequencies - 1 values)')),
    'pattern.width': (PROJECTOR_WIDTH, _desc(
        'projector width, px', lo=1, hi=16384, integer=True)),
    'pattern.height': (PROJECTOR_HEIGHT, _desc(
        'projector height, px', lo=1, hi=16384, integer=True)),
    'timing.settle': (0.0, _desc(
        'delay between showing a pattern and triggering, s', lo=0.0, hi=10.0)),
    'timing.frame_timeout': (2.0, _desc('longest wait for one frame, s', lo=0.001, hi=60.0)),
    'timing.max_retries': (2, _desc('extra attempts per frame', lo=0, hi=100, integer=True)),
    'timing.sequence_timeout': (0.0, _desc(
        'default deadline of a sequence, s; 0: none', lo=0.0, hi=3600.0)),
    'camera.width': (0, _desc('required frame width, px; 0: any', lo=0, hi=65535, integer=True)),
    'camera.height': (0, _desc(
        'required frame height, px; 0: any', lo=0, hi=65535, integer=True)),
    'files.path': ('', _desc('recording folder (manifest.yaml)', read_only=True)),
    'files.loop': (True, _desc(
        'replay the recording again after its last sequence', read_only=True)),
    'files.stamps': ('recorded', _desc("stamps: 'recorded' or 'now'", read_only=True)),
    'genicam.cti': ('', _desc(
        'GenTL producer .cti; empty: GENICAM_GENTL64_PATH', read_only=True)),
    'genicam.device': ('', _desc('serial, id, user name or model; empty: first', read_only=True)),
    'genicam.pixel_format': ('Mono8', _desc('Mono8, Mono10, Mono12 or Mono16', read_only=True)),
    'genicam.trigger_mode': ('off', _desc('off, software or hardware', read_only=True)),
    'genicam.trigger_source': ('Line0', _desc('hardware trigger input', read_only=True)),
    'genicam.trigger_selector': ('FrameStart', _desc('TriggerSelector', read_only=True)),
    'genicam.trigger_activation': ('RisingEdge', _desc('TriggerActivation', read_only=True)),
    'genicam.trigger_delay': (0.0, _desc(
        'TriggerDelay, s; 0: leave', read_only=True, lo=0.0, hi=10.0)),
    'genicam.exposure_time': (0.0, _desc(
        'ExposureTime, s; 0: leave', read_only=True, lo=0.0, hi=10.0)),
    'genicam.features': ([''], _desc("further GenICam features, 'Name=value'", read_only=True)),
    'genicam.skip_frames': (0, _desc(
        'frames dropped after each trigger when streaming',
        read_only=True, lo=0, hi=100, integer=True)),
    'genicam.timestamps': ('aligned', _desc(
        "'aligned' (device clock on host epoch) or 'camera' (raw device clock)", read_only=True)),
    'window.display': (1, _desc(
        'SDL display index of the projector', read_only=True, lo=0, hi=16, integer=True)),
    'window.fullscreen': (True, _desc(
        'full-screen window (must match the pattern size)', read_only=True)),
    'window.video_driver': ('', _desc(
        "SDL video driver; '' default, 'dummy' headless", read_only=True)),
    'lightcrafter.mode': ('video', _desc(
        "'video' or 'pattern' (hardware trigger out)", read_only=True)),
    'lightcrafter.exposure': (1 / 60, _desc(
        'pattern-mode exposure, s', read_only=True, lo=0.0001, hi=1.0)),
}

_CHOICES = {'backend': BACKENDS, 'projector': PROJECTORS, 'mode': MODES,
            'files.stamps': ('recorded', 'now'),
            'genicam.trigger_mode': ('off', 'software', 'hardware'),
            'genicam.timestamps': ('aligned', 'camera'),
            'lightcrafter.mode': ('video', 'pattern')}


class TriggerDriver(Node):
    """trigger_driver: see the module docstring and the package README."""

    def __init__(self, **kwargs):
        super().__init__('trigger_driver', namespace='slvs', **kwargs)
        self._values = {}
        self.add_on_set_parameters_callback(self._on_set_parameters)
        for name, (default, desc) in PARAMETERS.items():
            self.declare_parameter(name, default, desc)
        self._values = {n: self.get_parameter(n).value for n in PARAMETERS}
        self._check(self._values)
        p = self._values
        self._backend = p['backend']
        self._depth = max(MIN_QUEUE_DEPTH, self._pattern_set(p).count)
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self._depth,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        self._frames_pub = self.create_publisher(FringeFrame, 'fringe/frames', reliable)
        self._diag_pub = self.create_publisher(DiagnosticArray, 'trigger_driver/diagnostics',
                                               QoSProfile(depth=10,
                                                          reliability=ReliabilityPolicy.RELIABLE))
        self._retries_total = 0
        self._sim = None
        if self._backend == 'sim':
            self._pattern_pub = self.create_publisher(PatternRequest, 'projector/pattern',
                                                      reliable)
            self._sim = SimRig(self._send_pattern_request,
                               lambda: self.get_clock().now().nanoseconds)
            self.create_subscription(Image, 'camera/image_raw', self._on_image, reliable,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        self._worker = CaptureWorker(
            self._open_backends, self._settings, self._publish_sequence,
            free_running=p['mode'] == 'free_running', period_s=p['free_running.period'],
            log_info=self.get_logger().info, log_warn=self.get_logger().warning,
            on_result=self._publish_diagnostics)
        self.create_service(Capture, 'capture', self._on_capture,
                            callback_group=ReentrantCallbackGroup())
        self._worker.start()
        ps = self._pattern_set(p)
        self.get_logger().info(
            f'trigger_driver ready: backend {self._backend}, {p["mode"]}, {ps.count} frames '
            f'per sequence (periods {[round(g.period_px, 3) for g in ps.groups]} px)')

    # -- parameters -----------------------------------------------------------------------

    @staticmethod
    def _pattern_set(p):
        return build_pattern_set(p['pattern.frequencies'], p['pattern.steps'],
                                 p['pattern.fringes'], p['pattern.width'], p['pattern.height'])

    def _check(self, p):
        for name, choices in _CHOICES.items():
            if p[name] not in choices:
                raise ValueError(f'{name} must be one of {", ".join(choices)}, '
                                 f'got {p[name]!r}')
        count = self._pattern_set(p).count
        depth = getattr(self, '_depth', None)
        if depth is not None and count > depth:
            raise ValueError(f'a sequence of {count} frames exceeds the fringe/frames queue '
                             f'depth {depth} fixed at start-up; restart the node')
        shape = (p['camera.height'], p['camera.width'])
        if (shape[0] == 0) != (shape[1] == 0):
            raise ValueError('camera.width and camera.height must both be 0 (any) or both '
                             'set')
        if p['backend'] != 'genicam' and p['projector'] != 'none':
            raise ValueError(f"projector {p['projector']!r} works with the genicam backend "
                             f"only; the {p['backend']} backend is its own projector")
        if p['backend'] == 'files' and not p['files.path']:
            raise ValueError('the files backend needs files.path (a recording folder)')
        for text in p['genicam.features']:
            if text and '=' not in text:
                raise ValueError(f"genicam.features entries are 'Name=value', got {text!r}")

    def _on_set_parameters(self, params):
        if not self._values:  # declaration: the full set is checked in __init__
            return SetParametersResult(successful=True)
        proposed = dict(self._values)
        proposed.update({p.name: p.value for p in params})
        try:
            self._check(proposed)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._values = proposed
        self._worker.period_s = proposed['free_running.period']
        return SetParametersResult(successful=True)

    def _settings(self):
        p = self._values
        shape = None if p['camera.width'] == 0 else (p['camera.height'], p['camera.width'])
        config = SequencerConfig(settle_s=p['timing.settle'],
                                 frame_timeout_s=p['timing.frame_timeout'],
                                 max_retries=p['timing.max_retries'], frame_shape=shape)
        return Settings(self._pattern_set(p), config, p['timing.sequence_timeout'])

    # -- backends (called in the worker thread) --------------------------------------------

    def _open_backends(self, pattern_set):
        p = self._values
        if self._backend == 'sim':
            self._sim.open(pattern_set)
            return self._sim, self._sim
        if self._backend == 'files':
            from slvs_phase.acquisition.files_backend import FilesSource
            src = FilesSource(p['files.path'], loop=p['files.loop'], stamps=p['files.stamps'])
            src.open()
            return src, src
        from slvs_phase.acquisition.genicam_backend import GenICamCamera
        camera = GenICamCamera(
            p['genicam.cti'], p['genicam.device'], p['genicam.pixel_format'],
            p['genicam.trigger_mode'], p['genicam.trigger_source'],
            p['genicam.trigger_selector'], p['genicam.trigger_activation'],
            p['genicam.trigger_delay'], p['genicam.exposure_time'],
            [f for f in p['genicam.features'] if f], p['genicam.skip_frames'],
            p['genicam.timestamps'])
        projector = self._make_projector(p)
        camera.open()
        try:
            projector.open(pattern_set)
        except Exception:
            camera.close()
            raise
        return projector, camera

    @staticmethod
    def _make_projector(p):
        if p['projector'] == 'none':
            return _NoProjector()
        from slvs_phase.acquisition.projector_window import WindowProjector
        window = WindowProjector(p['window.display'], p['window.fullscreen'],
                                 p['window.video_driver'])
        if p['projector'] == 'window':
            return window
        from slvs_phase.acquisition.lightcrafter import LightCrafterProjector
        return LightCrafterProjector(window, p['lightcrafter.mode'], p['lightcrafter.exposure'])

    # -- sim backend ------------------------------------------------------------------------

    def _send_pattern_request(self, stamp_ns, sequence_id, index, count, pattern, pattern_set):
        msg = PatternRequest()
        _ns_to_time(stamp_ns, msg.header.stamp)
        msg.header.frame_id = self._values['projector_frame_id']
        msg.sequence_id = int(sequence_id)
        msg.index = int(index)
        msg.count = int(count)
        msg.pattern = self._pattern_msg(pattern, pattern_set)
        if self._pattern_pub.get_subscription_count() == 0:
            raise DeviceError('nobody subscribes to projector/pattern: is sim_camera running?')
        self._pattern_pub.publish(msg)

    def _on_image(self, msg):
        stamp = _time_to_ns(msg.header.stamp)
        try:
            image = image_to_array(msg.height, msg.width, msg.encoding, msg.is_bigendian,
                                   msg.step, msg.data, accept=('mono8', 'mono16'))
        except ValueError as exc:
            if not self._sim.on_image(stamp, error=str(exc)):
                self.get_logger().warning(f'dropped an unusable camera image: {exc}')
            return
        self._sim.on_image(stamp, image.copy())

    # -- output -----------------------------------------------------------------------------

    @staticmethod
    def _pattern_msg(pattern, pattern_set):
        m = FringePattern()
        m.group = int(pattern.group)
        m.period_px = float(pattern.period_px)
        m.steps = int(pattern.steps)
        m.step = int(pattern.step)
        m.phase_shift = float(pattern.phase_shift)
        m.width_px = int(pattern_set.width)
        m.height_px = int(pattern_set.height)
        return m

    def _publish_sequence(self, result, pattern_set):
        frame_id = self._values['frame_id']
        periods = [float(g.period_px) for g in pattern_set.groups]
        steps = [int(g.steps) for g in pattern_set.groups]
        msgs = []
        for cf in result.frames:
            msg = FringeFrame()
            _ns_to_time(cf.frame.stamp_ns, msg.header.stamp)
            msg.header.frame_id = frame_id
            msg.sequence_id = result.sequence_id
            msg.index = cf.pattern.index
            msg.count = result.count
            msg.pattern = self._pattern_msg(cf.pattern, pattern_set)
            msg.group_periods_px = periods
            msg.group_steps = steps
            image = np.ascontiguousarray(cf.frame.image)
            msg.image.header = msg.header
            msg.image.height, msg.image.width = image.shape
            msg.image.encoding = 'mono8' if image.dtype == np.uint8 else 'mono16'
            msg.image.is_bigendian = int(image.dtype.byteorder == '>')
            msg.image.step = image.shape[1] * image.itemsize
            data = array.array('B')
            data.frombytes(image.data.cast('B'))  # one copy, no per-element checks
            msg.image.data = data
            msgs.append(msg)
        for msg in msgs:
            self._frames_pub.publish(msg)

    def _publish_diagnostics(self, result):
        self._retries_total += result.retries
        status = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: capture',
                                  hardware_id=self._backend)
        status.level = DiagnosticStatus.OK if result.success else DiagnosticStatus.ERROR
        status.message = 'sequence published' if result.success else result.message
        values = {'sequence_id': result.sequence_id, 'frames': len(result.frames),
                  'count': result.count, 'retries': result.retries,
                  'abort_reason': '' if result.reason is None else result.reason.value,
                  'published_total': self._worker.published,
                  'aborted_total': self._worker.aborted, 'retries_total': self._retries_total}
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    def _on_capture(self, request, response):
        timeout = float(request.timeout)
        if not (math.isfinite(timeout) and timeout >= 0):
            response.success = False
            response.message = f'capture timeout must be >= 0 s (0: default), got {timeout}'
            return response
        p = self._values
        count = self._pattern_set(p).count
        worst = count * (p['timing.max_retries'] + 1) * (p['timing.settle'] +
                                                         p['timing.frame_timeout'])
        bound = (timeout or p['timing.sequence_timeout'] or worst) * 2 + 10.0
        result = self._worker.capture(timeout, wait_s=bound)
        response.success = result.success
        response.sequence_id = result.sequence_id if result.success else 0
        response.frames = len(result.frames) if result.success else 0
        response.message = result.message
        if not result.success:
            self.get_logger().warning(f'capture failed: {result.message}')
        return response

    def destroy_node(self):
        self._worker.stop()
        return super().destroy_node()


def main(args=None):
    rclpy.init(args=args)
    node = None
    executor = None
    try:
        try:
            node = TriggerDriver()
        except ValueError as exc:  # bad parameters: say which, without a traceback
            rclpy.logging.get_logger('trigger_driver').fatal(str(exc))
            sys.exit(2)
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
