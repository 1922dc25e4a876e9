"""The trigger_driver node: captures fringe sequences and publishes them on fringe/frames.

For every pattern of the set it shows the pattern, waits the settling delay, triggers or
awaits the camera frame, and, once the whole sequence is in, publishes one
slvs_msgs/FringeFrame per pattern (reliable, depth >= the sequence length). A sequence that
was aborted (a frame missing after its retries, a device fault, the deadline) is never
published. Work happens in slvs_phase.acquisition (sequencer, worker, backends); this node
declares the parameters, builds the backends, converts messages.

Interfaces (relative to the node's namespace, /slvs by default):
- service 'capture' (slvs_msgs/Capture): capture one sequence; returns once it is published
  (success, sequence_id, frames) or failed (message). `kind` KIND_FRINGE (0, default):
  the fringe set of the pattern.* parameters; KIND_CALIBRATION: one calibration view
  (slvs_phase.patterns.CalibrationSequence of the calibration.* parameters: white, black,
  a column set, a row set), published with FringeFrame.kind KIND_CALIBRATION and every
  frame's FringePattern.direction (the phase_decoder ignores it); one sequence, the
  exposure left as it is. Calibration captures need a projector the driver draws on (sim,
  or genicam with the window or LightCrafter projector); a recording (files) or
  `projector: none` refuses them.
- 'fringe/frames' (slvs_msgs/FringeFrame, out).
- 'trigger_driver/diagnostics' (diagnostic_msgs/DiagnosticArray): after every sequence,
  OK or ERROR with the abort message, counts of published / aborted sequences and retries.
- backend 'sim' only: 'projector/pattern' (slvs_msgs/PatternRequest, out) and
  'camera/image_raw' (sensor_msgs/Image, in), answered by sim_camera with the request's
  stamp.

Exposure (`exposure.*`, off by default): with `exposure.control` the driver measures every
published capture from its own frames (the fraction of lit pixels that saturated and the
90th percentile of the finest group's modulation, on a subsample; the driver has the frames
already, so the next capture's exposure is known before it starts, whether or not a decoder
runs) and sets the next exposure (ExposureController: bounded steps inside [exposure.min,
exposure.max], one logged line per capture). With `exposure.hdr_exposures` 2 or 3 a
capture is that many sequences at a bracket of exposures `exposure.hdr_ratio` apart, in
consecutive sequence ids, published only when all are complete; every frame carries its
exposure (FringeFrame.exposure_time / exposure_index / exposure_count) and the
phase_decoder fuses them into one map. The actuator is the camera's exposure time
(genicam: ExposureTime; sim: PatternRequest.exposure_time, which sim_camera honours).

Parameters: `TriggerDriverParams`; the package README's table ("Trigger driver and
backends") and config/trigger_driver.yaml are generated from it.
"""

from dataclasses import dataclass
import math
import threading

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from slvs_msgs.msg import FringeFrame, FringePattern, PatternRequest
from slvs_msgs.srv import Capture

from slvs_phase.acquisition.base import DeviceError, Projector
from slvs_phase.acquisition.exposure import ExposureParams, ExposurePlanner
from slvs_phase.acquisition.sequencer import SequencerConfig
from slvs_phase.acquisition.sim_backend import SimRig
from slvs_phase.acquisition.worker import CaptureWorker, Settings
from slvs_phase.parameters import check_fields, param
from slvs_phase.patterns import (
    calibration_sequence, CalibrationFrame, CalibrationSequence, dual_frequency,
    PROJECTOR_HEIGHT, PROJECTOR_WIDTH, triple_frequency)
from slvs_phase.ros.conversions import array_to_image, image_to_array, ns_to_stamp, stamp_to_ns
from slvs_phase.ros.entry import run_node
from slvs_phase.ros.params import NodeParameters

BACKENDS = ('sim', 'files', 'genicam')
PROJECTORS = ('none', 'window', 'lightcrafter')
MODES = ('on_demand', 'free_running')
MIN_QUEUE_DEPTH = 50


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


@dataclass(frozen=True)
class TriggerDriverParams:
    """The trigger_driver's parameters (ROS names in `name=`).

    Read-only ones configure devices at start-up. The node's own dataclass: the pattern
    set, the sequencer's timing and the backends' settings are spread over several cores
    with other names and defaults.
    """

    backend: str = param('sim', 'camera/projector backend', choices=BACKENDS, read_only=True)
    projector: str = param('none', 'projector with the genicam backend', choices=PROJECTORS,
                           read_only=True)
    mode: str = param('on_demand', 'on_demand (capture service) or free_running',
                      choices=MODES, read_only=True)
    free_running_period: float = param(
        0.0, 'free running: shortest time between sequence starts', 's', lo=0.0, hi=3600.0,
        name='free_running.period')
    frame_id: str = param('camera_optical_frame', 'frame_id of the fringe frames')
    projector_frame_id: str = param('projector_optical_frame',
                                    'frame_id of the pattern requests (sim)')
    # the default set is patterns.default_pattern_set() (its docstring says why)
    pattern_frequencies: int = param(3, 'frequency groups: 2 (dual) or 3 (triple)', lo=2,
                                     hi=3, name='pattern.frequencies')
    pattern_steps: tuple = param(
        (6, 6, 8), 'phase steps per group (one value for all groups, or one per group)',
        hi=1000, name='pattern.steps')
    pattern_fringes: tuple = param(
        (4.0, 24.0), 'fringes across the projector width of each non-unit group '
        '(frequencies - 1 values)', lo=1.0, hi=1e4, name='pattern.fringes')
    pattern_width: int = param(PROJECTOR_WIDTH, 'projector width', 'px', lo=1, hi=16384,
                               name='pattern.width')
    pattern_height: int = param(PROJECTOR_HEIGHT, 'projector height', 'px', lo=1,
                                hi=16384, name='pattern.height')
    calibration_steps: int = param(
        10, 'calibration captures: phase steps of every group of the column and row sets',
        lo=3, hi=100, name='calibration.steps')
    calibration_fringes: float = param(
        16.0, 'calibration captures: fringes across the projector width in the column '
        "set's high-frequency group", lo=1.0, hi=1e4, name='calibration.fringes')
    calibration_rows_fringes: float = param(
        0.0, 'calibration captures: fringes across the projector height in the row set; '
        '0: calibration.fringes', lo=0.0, hi=1e4, name='calibration.rows_fringes')
    timing_settle: float = param(0.0, 'delay between showing a pattern and triggering', 's',
                                 lo=0.0, hi=10.0, name='timing.settle')
    timing_frame_timeout: float = param(2.0, 'longest wait for one frame', 's', lo=0.001,
                                        hi=60.0, name='timing.frame_timeout')
    timing_max_retries: int = param(2, 'extra attempts per frame', lo=0, hi=100,
                                    name='timing.max_retries')
    timing_match_timeout: float = param(
        5.0, 'sim: longest wait for sim_camera to subscribe to projector/pattern before a '
        'capture fails', 's', lo=0.0, hi=600.0, name='timing.match_timeout')
    timing_sequence_timeout: float = param(
        0.0, 'default deadline of a sequence; 0: none', 's', lo=0.0, hi=3600.0,
        name='timing.sequence_timeout')
    camera_width: int = param(0, 'required frame width; 0: any', 'px', lo=0, hi=65535,
                              name='camera.width')
    camera_height: int = param(0, 'required frame height; 0: any', 'px', lo=0, hi=65535,
                               name='camera.height')
    files_path: str = param('', 'recording folder (manifest.yaml)', read_only=True,
                            name='files.path')
    files_loop: bool = param(True, 'replay the recording again after its last sequence',
                             read_only=True, name='files.loop')
    files_stamps: str = param('recorded', 'stamps of the replayed frames',
                              choices=('recorded', 'now'), read_only=True, name='files.stamps')
    genicam_cti: str = param('', 'GenTL producer .cti; empty: GENICAM_GENTL64_PATH',
                             read_only=True, name='genicam.cti')
    genicam_device: str = param('', 'serial, id, user name or model; empty: first',
                                read_only=True, name='genicam.device')
    genicam_pixel_format: str = param('Mono8', 'PixelFormat',
                                      choices=('Mono8', 'Mono10', 'Mono12', 'Mono16'),
                                      read_only=True, name='genicam.pixel_format')
    genicam_trigger_mode: str = param('off', 'trigger mode',
                                      choices=('off', 'software', 'hardware'),
                                      read_only=True, name='genicam.trigger_mode')
    genicam_trigger_source: str = param('Line0', 'hardware trigger input', read_only=True,
                                        name='genicam.trigger_source')
    genicam_trigger_selector: str = param('FrameStart', 'TriggerSelector', read_only=True,
                                          name='genicam.trigger_selector')
    genicam_trigger_activation: str = param('RisingEdge', 'TriggerActivation',
                                            read_only=True, name='genicam.trigger_activation')
    genicam_trigger_delay: float = param(0.0, 'TriggerDelay; 0: leave', 's', lo=0.0,
                                         hi=10.0, read_only=True, name='genicam.trigger_delay')
    genicam_exposure_time: float = param(0.0, 'ExposureTime; 0: leave', 's', lo=0.0,
                                         hi=10.0, read_only=True,
                                         name='genicam.exposure_time')
    genicam_features: tuple = param(('',), "further GenICam features, 'Name=value'",
                                    read_only=True, name='genicam.features')
    genicam_skip_frames: int = param(0, 'frames dropped after each trigger when streaming',
                                     lo=0, hi=100, read_only=True,
                                     name='genicam.skip_frames')
    genicam_timestamps: str = param(
        'aligned', "'aligned' (device clock on host epoch) or 'camera' (raw device clock)",
        choices=('aligned', 'camera'), read_only=True, name='genicam.timestamps')
    window_display: int = param(1, 'SDL display index of the projector', lo=0, hi=16,
                                read_only=True, name='window.display')
    window_fullscreen: bool = param(True, 'full-screen window (must match the pattern size)',
                                    read_only=True, name='window.fullscreen')
    window_video_driver: str = param('', "SDL video driver; '' default, 'dummy' headless",
                                     read_only=True, name='window.video_driver')
    lightcrafter_mode: str = param('video', "'video' or 'pattern' (hardware trigger out)",
                                   choices=('video', 'pattern'), read_only=True,
                                   name='lightcrafter.mode')
    lightcrafter_exposure: float = param(1 / 60, 'pattern-mode exposure', 's', lo=0.0001,
                                         hi=1.0, read_only=True, name='lightcrafter.exposure')
    exposure_control: bool = param(
        False, 'set the next exposure from the saturation and modulation of the last capture',
        name='exposure.control')
    exposure_initial: float = param(
        0.008, 'first exposure of the control, and the centre of the HDR bracket (unused '
        'when control is off and hdr_exposures is 1: the camera keeps its own)', 's',
        lo=1e-6, hi=10.0, name='exposure.initial')
    exposure_min: float = param(1e-4, 'shortest exposure the control sets', 's', lo=1e-6,
                                hi=10.0, name='exposure.min')
    exposure_max: float = param(0.1, 'longest exposure the control sets', 's', lo=1e-6,
                                hi=10.0, name='exposure.max')
    exposure_target_modulation: float = param(
        60.0, "wanted 90th percentile of the lit pixels' modulation B' of the finest group",
        'DN', lo=1.0, hi=65535.0, name='exposure.target_modulation')
    exposure_max_saturated: float = param(
        0.02, 'largest tolerated fraction of lit pixels saturated in some frame', lo=0.0,
        hi=0.99, name='exposure.max_saturated')
    exposure_max_step: float = param(4.0, 'largest exposure factor per capture', lo=1.01,
                                     hi=100.0, name='exposure.max_step')
    exposure_hdr_exposures: int = param(
        1, 'sequences per capture at a bracket of exposures (1: no HDR)', choices=(1, 2, 3),
        name='exposure.hdr_exposures')
    exposure_hdr_ratio: float = param(4.0, 'factor between neighbouring exposures of the '
                                      'HDR bracket', lo=1.01, hi=100.0,
                                      name='exposure.hdr_ratio')
    exposure_saturation_dn: int = param(
        0, 'a pixel at or above this in some frame is saturated; 0: the frame full scale',
        'DN', lo=0, hi=65535, name='exposure.saturation_dn')

    def __post_init__(self):
        check_fields(self)
        self.pattern_set()
        self.calibration_sequence()
        if (self.camera_height == 0) != (self.camera_width == 0):
            raise ValueError('camera.width and camera.height must both be 0 (any) or both '
                             'set')
        if self.backend != 'genicam' and self.projector != 'none':
            raise ValueError(f'projector {self.projector!r} works with the genicam backend '
                             f'only; the {self.backend} backend is its own projector')
        if self.backend == 'files' and not self.files_path:
            raise ValueError('the files backend needs files.path (a recording folder)')
        for text in self.genicam_features:
            if text and '=' not in text:
                raise ValueError(f"genicam.features entries are 'Name=value', got {text!r}")
        planner = self.exposure_planner()
        if planner.active and self.backend == 'files':
            raise ValueError('exposure.control and exposure.hdr_exposures > 1 need a camera '
                             'that sets its exposure; a recording (files backend) cannot')

    def exposure_planner(self):
        """The ExposurePlanner of the exposure.* parameters (ValueError naming what is wrong)."""
        params = ExposureParams(
            min_exposure=self.exposure_min, max_exposure=self.exposure_max,
            target_modulation_dn=self.exposure_target_modulation,
            max_saturated=self.exposure_max_saturated, max_step=self.exposure_max_step,
            hdr_exposures=self.exposure_hdr_exposures, hdr_ratio=self.exposure_hdr_ratio)
        return ExposurePlanner(params, self.exposure_control, self.exposure_initial,
                               self.exposure_saturation_dn or None)

    def pattern_set(self):
        """The PatternSet of the pattern.* parameters (ValueError naming what is wrong)."""
        return build_pattern_set(self.pattern_frequencies, self.pattern_steps,
                                 self.pattern_fringes, self.pattern_width, self.pattern_height)

    def calibration_sequence(self):
        """The CalibrationSequence of the calibration.* parameters (ValueError if refused)."""
        return build_calibration_sequence(self.calibration_steps, self.calibration_fringes,
                                          self.calibration_rows_fringes, self.pattern_width,
                                          self.pattern_height)


def build_calibration_sequence(steps, fringes, rows_fringes, width, height):
    """The calibration.* parameters' CalibrationSequence (rows_fringes 0: `fringes`)."""
    return calibration_sequence(int(steps), float(fringes),
                                float(rows_fringes) or float(fringes), int(width), int(height))


#: the parameter classes of this node (README table, config/trigger_driver.yaml, tests)
PARAMETER_CLASSES = (TriggerDriverParams,)


class TriggerDriver(Node):
    """trigger_driver: see the module docstring and the package README."""

    #: its executor's threads (`slvs_phase.ros.executor.node_executor`)
    executor_threads = 3

    def __init__(self, **kwargs):
        super().__init__('trigger_driver', namespace='slvs', **kwargs)
        self._depth = None
        self._worker = None
        self.parameters = NodeParameters(self, *PARAMETER_CLASSES, check=self._check,
                                         on_change=self._on_parameters_changed)
        self._values = self.parameters.values
        p = self._values
        self._backend = p['backend']
        self._depth = max(MIN_QUEUE_DEPTH, self._pattern_set(p).count,
                          self._calibration_sequence(p).count)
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
            self._matched = threading.Condition()
            self._closing = False
            self._pattern_pub = self.create_publisher(
                PatternRequest, 'projector/pattern', reliable,
                event_callbacks=PublisherEventCallbacks(matched=self._on_pattern_matched))
            # a sequence requested at once, as a hardware-triggered rig runs it
            self._sim = SimRig(self._send_pattern_request,
                               lambda: self.get_clock().now().nanoseconds, sequence=True)
            self.create_subscription(Image, 'camera/image_raw', self._on_image, reliable,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        self._worker = CaptureWorker(
            self._open_backends, self._settings, self._publish_sequence,
            free_running=p['mode'] == 'free_running', period_s=p['free_running.period'],
            log_info=self.get_logger().info, log_warn=self.get_logger().warning,
            on_result=self._publish_diagnostics,
            exposure=self._new_planner())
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

    @staticmethod
    def _calibration_sequence(p):
        return build_calibration_sequence(p['calibration.steps'], p['calibration.fringes'],
                                          p['calibration.rows_fringes'], p['pattern.width'],
                                          p['pattern.height'])

    def _check(self, p):
        """Constraints on the node's state (TriggerDriverParams checks the rest)."""
        for what, count in (('a sequence', self._pattern_set(p).count),
                            ('a calibration sequence', self._calibration_sequence(p).count)):
            if self._depth is not None and count > self._depth:
                raise ValueError(f'{what} of {count} frames exceeds the fringe/frames queue '
                                 f'depth {self._depth} fixed at start-up; restart the node')

    def _on_parameters_changed(self, changed):
        self._values = self.parameters.values
        if self._worker is not None:
            self._worker.period_s = self._values['free_running.period']
            if any(k.startswith('exposure.') for k in changed):
                self._worker.exposure = self._new_planner(self._worker.exposure)

    def _new_planner(self, old=None):
        """The planner of the exposure.* values, keeping `old`'s learnt exposure when on."""
        planner = self.parameters.build(TriggerDriverParams).exposure_planner()
        if old is not None and old.control and planner.control:
            planner.controller.carry_over(old.controller)
        return planner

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
        ns_to_stamp(stamp_ns, msg.header.stamp)
        msg.header.frame_id = self._values['projector_frame_id']
        msg.sequence_id = int(sequence_id)
        msg.index = int(index)
        msg.count = int(count)
        msg.pattern = self._pattern_msg(pattern, pattern_set)
        msg.exposure_time = float(self._sim.exposure_s)
        if not self._wait_pattern_subscriber(self._values['timing.match_timeout']):
            raise DeviceError('nobody subscribes to projector/pattern: is sim_camera running? '
                              f'(waited timing.match_timeout = '
                              f'{self._values["timing.match_timeout"]:g} s)')
        self._pattern_pub.publish(msg)

    def _on_pattern_matched(self, _info):
        with self._matched:
            self._matched.notify_all()

    def _wait_pattern_subscriber(self, timeout_s):
        """True once projector/pattern has a subscriber, waiting at most `timeout_s` s.

        Woken by the publisher's matched event (sim_camera started after the driver, or
        discovery still running); the count is read again on every wake-up.
        """
        with self._matched:
            self._matched.wait_for(lambda: self._closing or
                                   self._pattern_pub.get_subscription_count() > 0, timeout_s)
            return not self._closing and self._pattern_pub.get_subscription_count() > 0

    def _on_image(self, msg):
        try:
            stamp = stamp_to_ns(msg.header.stamp, 'camera image stamp')
        except ValueError as exc:
            self.get_logger().warning(f'dropped a camera image: {exc}')
            return
        try:
            image = image_to_array(msg, accept=('mono8', 'mono16'))
        except ValueError as exc:
            if not self._sim.on_image(stamp, error=str(exc)):
                self.get_logger().warning(f'dropped an unusable camera image: {exc}')
            return
        self._sim.on_image(stamp, image.copy())

    # -- output -----------------------------------------------------------------------------

    @staticmethod
    def _pattern_msg(pattern, pattern_set):
        m = FringePattern()
        if isinstance(pattern, CalibrationFrame):
            m.direction = {'flat': FringePattern.DIRECTION_FLAT,
                           'columns': FringePattern.DIRECTION_COLUMNS,
                           'rows': FringePattern.DIRECTION_ROWS}[pattern.direction]
            m.level = float(pattern.level)
        elif getattr(pattern, 'direction', 'columns') == 'rows':
            m.direction = FringePattern.DIRECTION_ROWS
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
        calibration = isinstance(pattern_set, CalibrationSequence)

        def groups(s):
            return ([float(g.period_px) for g in s.groups], [int(g.steps) for g in s.groups])
        if calibration:
            meta = {'flat': ([], []), 'columns': groups(pattern_set.columns),
                    'rows': groups(pattern_set.rows)}
        else:
            periods, steps = groups(pattern_set)
        msgs = []
        for cf in result.frames:
            if calibration:
                periods, steps = meta[cf.pattern.direction]
            msg = FringeFrame()
            ns_to_stamp(cf.frame.stamp_ns, msg.header.stamp)
            msg.header.frame_id = frame_id
            msg.sequence_id = result.sequence_id
            msg.index = cf.pattern.index
            msg.count = result.count
            msg.pattern = self._pattern_msg(cf.pattern, pattern_set)
            msg.group_periods_px = periods
            msg.group_steps = steps
            msg.exposure_time = float(result.exposure_time)
            msg.exposure_index = int(result.exposure_index)
            msg.exposure_count = int(result.exposure_count)
            msg.kind = FringeFrame.KIND_CALIBRATION if calibration else FringeFrame.KIND_FRINGE
            array_to_image(cf.frame.image, header=msg.header, msg=msg.image)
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
                  'aborted_total': self._worker.aborted, 'retries_total': self._retries_total,
                  'exposure_time_s': f'{result.exposure_time:.6g}',
                  'exposure_count': result.exposure_count}
        adj = self._worker.adjustment
        if adj is not None:
            values['next_exposure_s'] = f'{adj.exposure:.6g}'
            values['exposure_adjustment'] = adj.message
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
        kind = int(request.kind)
        sequence = None
        if kind == Capture.Request.KIND_CALIBRATION:
            if self._backend == 'files' or (self._backend == 'genicam' and
                                            p['projector'] == 'none'):
                response.success = False
                why = ('a recording replays its own frames' if self._backend == 'files' else
                       'projector none: the driver does not draw the patterns')
                response.message = (f'calibration captures need a projector the driver draws '
                                    f'on (sim, or genicam with projector window or '
                                    f'lightcrafter): {why}')
                self.get_logger().warning(f'capture refused: {response.message}')
                return response
            sequence = self._calibration_sequence(p)
        elif kind != Capture.Request.KIND_FRINGE:
            response.success = False
            response.message = (f'capture kind must be {Capture.Request.KIND_FRINGE} (fringe) '
                                f'or {Capture.Request.KIND_CALIBRATION} (calibration), '
                                f'got {kind}')
            self.get_logger().warning(f'capture refused: {response.message}')
            return response
        count = (sequence or self._pattern_set(p)).count
        worst = count * (p['timing.max_retries'] + 1) * (p['timing.settle'] +
                                                         p['timing.frame_timeout'])
        # every sequence of an HDR bracket has the deadline of its own
        hdr = 1 if sequence is not None else p['exposure.hdr_exposures']
        bound = (timeout or p['timing.sequence_timeout'] or worst) * 2 * hdr + 10.0
        result = self._worker.capture(timeout, wait_s=bound, sequence=sequence)
        response.success = result.success
        response.sequence_id = result.sequence_id if result.success else 0
        response.frames = len(result.frames) * result.exposure_count if result.success else 0
        response.message = result.message
        if not result.success:
            self.get_logger().warning(f'capture failed: {result.message}')
        return response

    def destroy_node(self):
        if self._sim is not None:
            with self._matched:
                self._closing = True
                self._matched.notify_all()
        self._worker.stop()
        return super().destroy_node()


def main(args=None):
    """Run the trigger_driver (exit status: 0, or 2 for a refused start-up parameter)."""
    return run_node(TriggerDriver, args, name='trigger_driver')


if __name__ == '__main__':
    raise SystemExit(main())
