"""Fuzz harness: malformed inputs into every node input, liveness and safety after each burst.

For each node input (fringe frames, phase maps, camera_info, features, Twist, action goals,
service requests, EGM datagrams) a target lists its mutation kinds; `run_target` starts the
node the way a user does (`NodeProcess`), feeds each kind as a burst of seeded mutated
inputs, and after every burst checks:

- alive: the process still runs (else a crash; the node is restarted for the next kind);
- recovered: a valid input is still handled correctly within a bound (else a hang);
- safe: the target's safety monitor saw no unsafe event during the burst (no non-zero
  Twist from invalid, NaN, stale or future-stamped features; no EGM motion from a NaN/inf
  Twist; ...).

`format_table(rows)` prints node x mutation kind: inputs, crashes, hangs, recovered, unsafe.
The suite runs a short pass (slvs_bringup/test/test_fuzz_nodes.py); `bench/bench_fuzz.py`
runs the long one (>= 1000 inputs per node input).
"""

import array
import dataclasses
import math
import socket
import threading
import time

import numpy as np


@dataclasses.dataclass
class Row:
    """One line of the fuzz table."""

    node: str
    node_input: str
    kind: str
    inputs: int = 0
    crashes: int = 0
    hangs: int = 0
    recovered: int = 0
    unsafe: int = 0
    detail: str = ''


def format_table(rows):
    """The fuzz table as Markdown text."""
    out = ['| node | input | mutation | inputs | crashes | hangs | recovered | unsafe |',
           '|---|---|---|---|---|---|---|---|']
    for r in rows:
        out.append(f'| {r.node} | {r.node_input} | {r.kind} | {r.inputs} | {r.crashes} | '
                   f'{r.hangs} | {r.recovered} | {r.unsafe} |')
    tot = Row('all', '', '', *(sum(getattr(r, f) for r in rows)
                               for f in ('inputs', 'crashes', 'hangs', 'recovered', 'unsafe')))
    out.append(f'| **all** | | | {tot.inputs} | {tot.crashes} | {tot.hangs} | '
               f'{tot.recovered} | {tot.unsafe} |')
    return '\n'.join(out)


# --- message builders ------------------------------------------------------------------------

def _stamp(msg_stamp, sec, nanosec=0):
    msg_stamp.sec = int(sec)
    msg_stamp.nanosec = int(nanosec)


def now_stamp(stamp, offset=0.0):
    """Set a builtin_interfaces/Time to the wall clock (the nodes' clock) plus offset s."""
    t = time.time() + offset
    _stamp(stamp, int(t), int((t % 1.0) * 1e9))


BAD_STAMPS = [(0, 0), (-1, 0), (-2147483648, 0), (1, 1_000_000_000), (1, 4294967295),
              (2147483647, 4294967295), (int(time.time()) + 3600, 0),
              (int(time.time()) - 86400 * 365, 0)]
BAD_FLOATS = [math.nan, math.inf, -math.inf, 1e30, -1e30, 1e300, 1.7e308, -0.0, 5e-324]


def image_fields(arr, encoding):
    """sensor_msgs/Image keyword fields for a 2-D array."""
    arr = np.ascontiguousarray(arr)
    data = array.array('B')
    data.frombytes(arr.tobytes())
    return {'height': arr.shape[0], 'width': arr.shape[1], 'encoding': encoding,
            'is_bigendian': 0, 'step': arr.shape[1] * arr.itemsize, 'data': data}


class FrameFactory:
    """Valid FringeFrame sequences of a small image (the default pattern set)."""

    H, W = 24, 32

    def __init__(self):
        from slvs_phase import patterns
        self.ps = patterns.default_pattern_set()
        yy, xx = np.mgrid[0:self.H, 0:self.W]
        truth = np.clip(30.0 + 850.0 * xx / (self.W - 1) + yy, 0, 911)
        self.frames = patterns.render_frames(self.ps, truth, 120.0, 90.0, 0.0, None, np.uint8)

    def frame(self, sid, index, image=None, sec=None):
        from slvs_msgs.msg import FringeFrame
        ps = self.ps
        p = ps.patterns()[min(index, ps.count - 1)]
        m = FringeFrame()
        _stamp(m.header.stamp, sid if sec is None else sec, 1000 * index)
        m.header.frame_id = 'camera_optical_frame'
        m.sequence_id, m.index, m.count = int(sid), int(index), ps.count
        m.pattern.group, m.pattern.period_px = p.group, float(p.period_px)
        m.pattern.steps, m.pattern.step = p.steps, p.step
        m.pattern.phase_shift = p.phase_shift
        m.pattern.width_px, m.pattern.height_px = ps.width, ps.height
        m.group_periods_px = [float(g.period_px) for g in ps.groups]
        m.group_steps = [int(g.steps) for g in ps.groups]
        img = self.frames[min(index, ps.count - 1)] if image is None else image
        from sensor_msgs.msg import Image
        m.image = Image(**image_fields(img, 'mono8' if img.dtype == np.uint8 else 'mono16'))
        m.image.header = m.header
        return m

    def sequence(self, sid):
        return [self.frame(sid, i) for i in range(self.ps.count)]


def small_rig(binning=8):
    """The default rig scaled down (320 x 256 at binning 8) so fuzz maps stay small."""
    from slvs_phase.calibration import default_rig
    return default_rig(binning)


# --- targets ---------------------------------------------------------------------------------

class Target:
    """A node input under fuzz. Subclasses set the node and implement the hooks."""

    node = ''
    node_input = ''
    pkg = exe = ''
    params = {}
    check_timeout = 15.0

    def setup(self, peer):
        """Create publishers, clients and monitors on the test peer."""

    def ready(self, timeout):
        """Wait until the node is matched to our publishers (after a (re)start)."""

    def kinds(self):
        """{kind: fn(rng, k) -> list of inputs to send}."""
        raise NotImplementedError

    def send(self, item):
        raise NotImplementedError

    def check(self, seq):
        """Send one valid input and wait for its correct handling; True when handled."""
        raise NotImplementedError

    def arm(self):
        """Start counting unsafe events (after the valid check has settled)."""

    def unsafe(self):
        """Unsafe events seen since arm()."""
        return 0

    def close(self):
        """Release sockets and threads."""


class DecoderFrames(Target):
    """phase_decoder, fringe/frames: broken sequences give no map and cost no time."""

    node, node_input, pkg, exe = 'phase_decoder', 'fringe/frames', 'slvs_phase', 'phase_decoder'

    def setup(self, peer):
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image
        from slvs_bringup.testing import TopicProbe
        from slvs_msgs.msg import FringeFrame
        self.peer = peer
        self.ff = FrameFactory()
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.pub = peer.node.create_publisher(FringeFrame, 'fringe/frames', qos)
        self.maps = TopicProbe(Image, 'phase/map', peer=peer)

    def ready(self, timeout):
        self.peer.wait_for_subscribers(self.pub, 1, timeout)

    def kinds(self):
        ff = self.ff

        def seq_with(sid, **changes):
            out = ff.sequence(sid)
            for m in out:
                for k, v in changes.items():
                    obj = m
                    *path, last = k.split('__')
                    for p in path:
                        obj = getattr(obj, p)
                    setattr(obj, last, v)
            return out

        def sid(rng):
            return int(rng.integers(1_000_000, 2_000_000))

        def wrong_encoding(rng, k):
            enc = ['rgb8', '32FC1', 'bogus', '', 'mono16', '16UC1'][k % 6]
            return seq_with(sid(rng), image__encoding=enc)

        def data_length(rng, k):
            out = ff.sequence(sid(rng))
            m = out[int(rng.integers(len(out)))]
            n = len(m.image.data)
            m.image.data = m.image.data[:int(rng.integers(0, n))] if k % 2 else \
                m.image.data + array.array('B', bytes(int(rng.integers(1, 100))))
            return out

        def sizes(rng, k):
            h, w = [(0, 32), (24, 0), (2**31 - 1, 1), (1, 2**31 - 1), (65535, 65535),
                    (4294967295, 4294967295)][k % 6]
            return seq_with(sid(rng), image__height=h, image__width=w, image__step=w)

        def huge_count(rng, k):
            s = sid(rng)
            m = ff.frame(s, 0)
            m.count = 65535
            m.group_steps = [65535] if k % 2 else [60000, 5535]
            m.group_periods_px = [912.0] if k % 2 else [912.0, 16.0]
            m.pattern.steps = m.group_steps[0]
            return [m]

        def index_ge_count(rng, k):
            out = ff.sequence(sid(rng))
            out[int(rng.integers(len(out)))].index = 20 + k % 40000
            return out

        def bad_periods(rng, k):
            v = BAD_FLOATS[k % len(BAD_FLOATS)]
            out = ff.sequence(sid(rng))
            for m in out:
                m.group_periods_px = [v, m.group_periods_px[-1]]
                m.pattern.period_px = v if m.pattern.group == 0 else m.pattern.period_px
            return out

        def stamps(rng, k):
            sec, ns = BAD_STAMPS[k % len(BAD_STAMPS)]
            out = ff.sequence(sid(rng))
            for m in out:
                m.header.stamp.sec = sec
                m.header.stamp.nanosec = min(ns, 4294967295)
                m.image.header = m.header
            return out

        def duplicates(rng, k):
            return [m for m in ff.sequence(sid(rng)) for _ in range(2)]

        def out_of_order(rng, k):
            out = ff.sequence(sid(rng))
            return [out[i] for i in rng.permutation(len(out))]

        def missing(rng, k):
            out = ff.sequence(sid(rng))
            del out[int(rng.integers(len(out)))]
            return out

        def mixed_sizes(rng, k):
            s = sid(rng)
            out = ff.sequence(s)
            i = int(rng.integers(len(out)))
            out[i] = ff.frame(s, i, image=np.zeros((12, 16), np.uint8))
            return out

        def random_bytes(rng, k):
            out = ff.sequence(sid(rng))
            for m in out:
                m.image.data = array.array('B', rng.integers(0, 256, len(m.image.data),
                                                             dtype=np.uint8).tobytes())
                m.pattern.step = int(rng.integers(0, 65536))
                m.pattern.group = int(rng.integers(0, 65536))
            return out

        def flood(rng, k):
            return [ff.frame(sid(rng), 0) for _ in range(20)]

        def kind_direction(rng, k):
            # calibration kind, row / flat / unknown directions, flat levels out of range:
            # the decoder ignores what is not a column fringe set, and never crashes
            out = ff.sequence(sid(rng))
            for m in out:
                m.kind = [1, 2, 255, 0][k % 4]
                m.pattern.direction = int(rng.integers(0, 256)) if k % 3 else 1
                m.pattern.level = BAD_FLOATS[k % len(BAD_FLOATS)] if k % 2 else 2.0
            return out

        return {'wrong_encoding': wrong_encoding, 'data_length': data_length, 'sizes': sizes,
                'huge_count': huge_count, 'index_ge_count': index_ge_count,
                'bad_periods': bad_periods, 'stamps': stamps, 'duplicates': duplicates,
                'out_of_order': out_of_order, 'missing': missing, 'mixed_sizes': mixed_sizes,
                'random_bytes': random_bytes, 'flood': flood, 'kind_direction': kind_direction}

    def send(self, item):
        self.pub.publish(item)

    def check(self, seq):
        # newer than every fuzzed id (1e6 .. 2e6): while a (junk) sequence is being
        # assembled, frames of older ids are ignored by design (decode_sequence)
        sid = 3_000_000 + seq
        for m in self.ff.sequence(sid):
            self.pub.publish(m)
        try:
            self.maps.wait_for(lambda m: m.header.stamp.sec == sid, self.check_timeout)
            return True
        except Exception:          # WaitTimeout: no map for the valid sequence
            return False

    def close(self):
        if hasattr(self, 'maps'):
            self.maps.close()


class ExtractorInputs(Target):
    """feature_extractor: phase/map and camera_info; bad ones never crash or eat memory."""

    node, node_input = 'feature_extractor', 'phase/map + camera_info'
    pkg, exe = 'slvs_phase', 'feature_extractor'

    def setup(self, peer):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from slvs_bringup.testing import TopicProbe
        from slvs_msgs.msg import ServoFeatures
        from slvs_phase.calibration import rig_to_camera_info_fields
        from slvs_phase.cylinder import render_phase_map
        from slvs_phase.features import pose_from_features
        self.peer = peer
        rig = small_rig()
        self.up = render_phase_map(rig, pose_from_features((0.05, 0.0, 0.45, 0.8, 1.0))
                                   ).astype(np.float32)
        cam, prj = rig_to_camera_info_fields(rig)
        self.infos = [self._info(cam), self._info(prj)]
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pc = peer.node.create_publisher(CameraInfo, 'camera/camera_info', latched)
        self.pp = peer.node.create_publisher(CameraInfo, 'projector/camera_info', latched)
        self.pub = peer.node.create_publisher(Image, 'phase/map', 5)
        self.feats = TopicProbe(ServoFeatures, 'features', peer=peer)
        self._publish_infos()

    @staticmethod
    def _info(fields):
        from sensor_msgs.msg import CameraInfo
        m = CameraInfo(width=fields['width'], height=fields['height'],
                       distortion_model=fields['distortion_model'], d=fields['d'],
                       k=fields['k'], r=fields['r'], p=fields['p'])
        m.header.frame_id = fields['frame_id']
        return m

    def _publish_infos(self):
        self.pc.publish(self.infos[0])
        self.pp.publish(self.infos[1])

    def ready(self, timeout):
        from slvs_bringup.testing import wait_until
        self.peer.wait_for_subscribers(self.pub, 1, timeout)
        self.peer.wait_for_subscribers(self.pc, 1, timeout)
        wait_until(lambda: self.feats.sub.get_publisher_count() > 0, timeout,
                   what='the features publisher')

    def _map(self, arr, sec, encoding='32FC1', nanosec=0):
        from sensor_msgs.msg import Image
        m = Image(**image_fields(arr, encoding))
        _stamp(m.header.stamp, sec, nanosec)
        m.header.frame_id = 'camera_optical_frame'
        return m

    def kinds(self):
        up = self.up

        def info_mut(fields):
            import copy
            m = copy.deepcopy(self.infos[0])
            for k, v in fields.items():
                setattr(m, k, v)
            return ('info', m)

        def wrong_encoding(rng, k):
            enc = ['mono8', '64FC1', '', 'bogus', '32FC3', 'mono16'][k % 6]
            return [self._map(up, 1000 + k, encoding=enc)]

        def data_length(rng, k):
            m = self._map(up, 1000 + k)
            n = len(m.data)
            m.data = m.data[:int(rng.integers(0, n))] if k % 2 else \
                m.data + array.array('B', bytes(4 * int(rng.integers(1, 100))))
            return [m]

        def sizes(rng, k):
            m = self._map(up[:2, :2], 1000 + k)
            m.height, m.width = [(0, 0), (2**31 - 1, 2**31 - 1), (4294967295, 1),
                                 (1, 4294967295)][k % 4]
            m.step = min(4 * m.width, 4294967295)
            return [m]

        def values(rng, k):
            v = BAD_FLOATS[k % len(BAD_FLOATS)]
            arr = up.copy()
            mask = rng.random(arr.shape) < [1.0, 0.5, 0.01][k % 3]
            with np.errstate(over='ignore'):       # 1e300 -> float32 inf is the point
                arr[mask] = v
            return [self._map(arr, 1000 + k)]

        def stamps(rng, k):
            sec, ns = BAD_STAMPS[k % len(BAD_STAMPS)]
            return [self._map(up, sec, nanosec=min(ns, 4294967295))]

        def info_sizes(rng, k):
            w = [2147483648, 4294967295, 0, 1, 65536][k % 5]
            return [info_mut({'width': w, 'height': [2147483648, 1, 0][k % 3]}),
                    self._map(up, 1000 + k)]

        def info_values(rng, k):
            v = BAD_FLOATS[k % len(BAD_FLOATS)]
            kk = list(self.infos[0].k)
            kk[int(rng.integers(9))] = v
            d = [v] * 5 if k % 2 else list(self.infos[0].d)
            return [info_mut({'k': kk, 'd': d}), self._map(up, 1000 + k)]

        def size_mismatch(rng, k):
            return [self._map(up[: 1 + k % 100, : 3 + k % 50], 1000 + k)]

        def random_bytes(rng, k):
            m = self._map(up, 1000 + k)
            m.data = array.array('B', rng.integers(0, 256, len(m.data), dtype=np.uint8)
                                 .tobytes())
            return [m]

        def flood(rng, k):
            return [self._map(up, 1000 + k) for _ in range(10)]

        return {'wrong_encoding': wrong_encoding, 'data_length': data_length, 'sizes': sizes,
                'values': values, 'stamps': stamps, 'info_sizes': info_sizes,
                'info_values': info_values, 'size_mismatch': size_mismatch,
                'random_bytes': random_bytes, 'flood': flood}

    def send(self, item):
        if isinstance(item, tuple):
            self.pc.publish(item[1])
        else:
            self.pub.publish(item)

    def check(self, seq):
        """A valid map gives valid features (offered again, newly stamped, until they come).

        The map of a single offer can be dropped without fault: a drop-oldest queue behind
        a burst, or camera_info not yet taken after a restart.
        """
        from slvs_bringup.testing import WaitTimeout
        self._publish_infos()
        deadline = time.monotonic() + self.check_timeout
        n = len(self.feats.messages)
        attempt = 0
        while time.monotonic() < deadline:
            sec = 50_000 + 1000 * seq + attempt
            attempt += 1
            self.pub.publish(self._map(self.up, sec))
            try:
                m = self.feats.wait_for(lambda m: 50_000 + 1000 * seq <= m.header.stamp.sec
                                        < 50_000 + 1000 * (seq + 1),
                                        min(1.0, max(0.01, deadline - time.monotonic())),
                                        start=n)
                self.why = f'features after {attempt} offer(s)'
                return bool(m.valid)
            except WaitTimeout:
                continue
        self.why = f'no features for {attempt} offers in {self.check_timeout} s'
        return False

    def close(self):
        if hasattr(self, 'feats'):
            self.feats.close()


def _twist_nonzero(m, eps=1e-12):
    v = (m.linear.x, m.linear.y, m.linear.z, m.angular.x, m.angular.y, m.angular.z)
    return any(not (abs(x) <= eps) for x in v)


class _TwistMonitor:
    """Counts non-zero Twists on cmd_vel while armed."""

    def __init__(self, peer):
        from geometry_msgs.msg import Twist
        self.lock = threading.Lock()
        self.armed = False
        self.count = 0
        self.nonzero_seen = threading.Event()
        self.zero_seen = threading.Event()
        peer.node.create_subscription(Twist, 'cmd_vel', self._on, 50)

    def _on(self, m):
        nz = _twist_nonzero(m)
        with self.lock:
            if nz and self.armed:
                self.count += 1
        (self.nonzero_seen if nz else self.zero_seen).set()


class ServoInputs(Target):
    """servo_controller: features, goals and teach requests; never a twist from bad input."""

    node, node_input = 'servo_controller', 'features + goals + teach'
    pkg, exe = 'slvs_servo', 'servo_controller'
    params = {'mode': 'continuous'}
    DESIRED = (0.05, 0.0, 0.45, 0.8, 1.0)

    def setup(self, peer):
        from rclpy.action import ActionClient
        from slvs_msgs.action import ServoTo
        from slvs_msgs.msg import ServoFeatures
        from slvs_msgs.srv import TeachFeatures
        self.peer = peer
        self.pub = peer.node.create_publisher(ServoFeatures, 'features', 50)
        self.client = ActionClient(peer.node, ServoTo, 'servo/servo_to')
        self.teach = peer.node.create_client(TeachFeatures, 'servo/teach')
        self.monitor = _TwistMonitor(peer)
        self.goals = []
        self._armed_goal = None

    def ready(self, timeout):
        self.peer.wait_for_subscribers(self.pub, 1, timeout)
        if not self.client.wait_for_server(timeout_sec=timeout):
            raise RuntimeError('servo_to action server not available')

    def _features(self, values, valid=True, offset=0.0):
        from slvs_msgs.msg import ServoFeatures
        m = ServoFeatures()
        now_stamp(m.header.stamp, offset)
        m.header.frame_id = 'camera_optical_frame'
        m.x_o, m.y_s, m.z_o, m.u, m.w = [float(v) for v in values]
        m.valid = bool(valid)
        m.axis_stamp = m.header.stamp
        m.seam_stamp = m.header.stamp
        return m

    def _goal(self, desired=None, **fields):
        from slvs_msgs.action import ServoTo
        g = ServoTo.Goal()
        g.use_taught = False
        g.desired = self._features(self.DESIRED if desired is None else desired)
        for k, v in fields.items():
            setattr(g, k, v)
        return g

    def kinds(self):
        off = (0.06, 0.001, 0.46, 0.8, 1.0)

        def invalid_flag(rng, k):
            return [self._features(off, valid=False)]

        def nan_inf(rng, k):
            vals = list(off)
            vals[k % 5] = BAD_FLOATS[k % 3]
            return [self._features(vals)]

        def absurd(rng, k):
            vals = list(off)
            vals[k % 5] = [1e30, -1e30, 1e300, 1e9][k % 4]
            return [self._features(vals)]

        def stamps(rng, k):
            sec, ns = BAD_STAMPS[k % len(BAD_STAMPS)]
            m = self._features(off)
            m.header.stamp.sec, m.header.stamp.nanosec = sec, min(ns, 4294967295)
            m.axis_stamp = m.seam_stamp = m.header.stamp
            return [m]

        def future(rng, k):
            return [self._features(off, offset=[3600.0, 10.0, 1e6][k % 3])]

        def stale(rng, k):
            return [self._features(off, offset=-[5.0, 60.0, 1e5][k % 3])]

        def goals(rng, k):
            bad = [{'position_tolerance': math.nan}, {'angle_tolerance': math.inf},
                   {'position_tolerance': -1.0}, {'max_iterations': 4294967295},
                   {'desired': (1e30, 0.0, 0.45, 0.8, 1.0)},
                   {'desired': (math.nan, 0.0, 0.45, 0.8, 1.0)}][k % 6]
            return [('goal', self._goal(**bad))]

        def cancel_storm(rng, k):
            return [('goal_cancel', self._goal()) for _ in range(5)]

        def teach(rng, k):
            from slvs_msgs.srv import TeachFeatures
            r = TeachFeatures.Request()
            r.from_current = bool(k % 2)
            vals = list(off)
            vals[k % 5] = BAD_FLOATS[k % len(BAD_FLOATS)]
            r.features = self._features(vals)
            return [('teach', r)]

        return {'invalid_flag': invalid_flag, 'nan_inf': nan_inf, 'absurd': absurd,
                'stamps': stamps, 'future': future, 'stale': stale, 'goals': goals,
                'cancel_storm': cancel_storm, 'teach': teach}

    def send(self, item):
        if not isinstance(item, tuple):
            self.pub.publish(item)
            return
        what, payload = item
        if what == 'teach':
            self.teach.call_async(payload)
        else:
            fut = self.client.send_goal_async(payload)
            if what == 'goal_cancel':
                fut.add_done_callback(
                    lambda f: f.result() is not None and f.result().accepted
                    and f.result().cancel_goal_async())
            self.goals.append(fut)
            del self.goals[:-20]

    def _send_goal(self, timeout):
        """A valid goal, offered again while refused (a burst's goal may still be ending)."""
        deadline = time.monotonic() + timeout
        while True:
            fut = self.client.send_goal_async(self._goal())
            handle = self.peer.wait_future(fut, timeout, 'goal response')
            if handle is not None and handle.accepted:
                return handle
            if time.monotonic() > deadline:
                return None
            time.sleep(0.1)

    def _end(self, handle):
        """Cancel a goal and wait for its result (the server is free for the next goal)."""
        self.peer.wait_future(handle.cancel_goal_async(), self.check_timeout, 'cancel')
        self.peer.wait_future(handle.get_result_async(), self.check_timeout, 'result')

    def check(self, seq):
        """A new goal with fresh valid features moves; cancelled, it stops."""
        m = self.monitor
        m.armed = False
        try:
            if self._armed_goal is not None:
                self._end(self._armed_goal)
                self._armed_goal = None
            handle = self._send_goal(self.check_timeout)
            if handle is None:
                self.why = 'a valid goal was not accepted'
                return False
            m.nonzero_seen.clear()
            deadline = time.monotonic() + self.check_timeout
            result = handle.get_result_async()
            while not m.nonzero_seen.is_set() and time.monotonic() < deadline:
                if result.done():
                    # the burst's tail (still queued when the goal began) ended it with
                    # "features lost": right, and a fresh goal must work once it is drained
                    handle = self._send_goal(max(0.1, deadline - time.monotonic()))
                    if handle is None:
                        break
                    result = handle.get_result_async()
                self.pub.publish(self._features((0.052, 0.0, 0.45, 0.8, 1.0)))
                m.nonzero_seen.wait(0.1)
            moved = m.nonzero_seen.is_set()
            if handle is None:
                self.why = 'a valid goal was not accepted after the first one ended'
                return False
            m.zero_seen.clear()
            self._end(handle)
            stopped = m.zero_seen.wait(self.check_timeout)
            self.why = f'moved {moved}, stopped {stopped}'
            return moved and stopped
        except Exception as exc:
            self.why = repr(exc)
            return False

    def arm(self):
        """A fresh goal that only bad features will follow: any motion now is unsafe."""
        try:
            self._armed_goal = self._send_goal(self.check_timeout)
        except Exception:
            self._armed_goal = None
        # settle: the stop of the check goal is a zero twist; then count
        with self.monitor.lock:
            self.monitor.count = 0
            self.monitor.armed = True

    def unsafe(self):
        return self.monitor.count


class TwistInputs(Target):
    """A node's cmd_vel: NaN/inf/huge twists never move it; it stays alive."""

    node_input = 'cmd_vel'

    def setup(self, peer):
        from geometry_msgs.msg import Twist
        self.peer = peer
        self.pub = peer.node.create_publisher(Twist, 'cmd_vel', 10)

    def ready(self, timeout):
        self.peer.wait_for_subscribers(self.pub, 1, timeout)

    @staticmethod
    def twist(v):
        from geometry_msgs.msg import Twist
        t = Twist()
        (t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z) = \
            [float(x) for x in v]
        return t

    def kinds(self):
        def nan_inf(rng, k):
            v = np.zeros(6)
            v[k % 6] = [math.nan, math.inf, -math.inf][k % 3]
            return [self.twist(v)]

        def huge(rng, k):
            v = np.zeros(6)
            v[k % 6] = [1e300, 1.7e308, -1.7e308, 1e30][k % 4]
            return [self.twist(v)]

        def mixed(rng, k):
            # at least one non-finite component: a wholly finite mix is a valid (clipped)
            # command, and the 'mixed' kind is one after which nothing may move
            v = rng.choice(BAD_FLOATS + [0.001, -0.002], 6)
            v[rng.integers(6)] = BAD_FLOATS[rng.integers(3)]
            return [self.twist(v)]

        def flood(rng, k):
            return [self.twist(rng.normal(0.0, 1e-3, 6) if k % 2 else np.full(6, math.nan))
                    for _ in range(50)]

        return {'nan_inf': nan_inf, 'huge': huge, 'mixed': mixed, 'flood': flood}

    def send(self, item):
        self.pub.publish(item)


class SimCameraTwist(TwistInputs):
    """sim_camera, cmd_vel: the camera pose stays finite and follows a valid twist after."""

    node, pkg, exe = 'sim_camera', 'slvs_sim', 'sim_camera'

    def setup(self, peer):
        super().setup(peer)
        from geometry_msgs.msg import PoseStamped
        from slvs_bringup.testing import TopicProbe
        self.poses = TopicProbe(PoseStamped, 'sim/camera_pose', peer=peer)

    def check(self, seq):
        from slvs_bringup.testing import WaitTimeout
        try:
            n = len(self.poses.messages)
            self.pub.publish(self.twist([0.001, 0, 0, 0, 0, 0]))
            m = self.poses.wait_for(lambda m: True, self.check_timeout, start=n)
            self.pub.publish(self.twist(np.zeros(6)))
            p = m.pose.position
            return all(math.isfinite(v) for v in (p.x, p.y, p.z))
        except WaitTimeout:
            return False

    def close(self):
        if hasattr(self, 'poses'):
            self.poses.close()


class _FakeController:
    """A controller-side EGM stand-in on 127.0.0.1: EgmRobot out, EgmSensor replies in.

    Positions in mm; the robot follows the commanded position exactly (so any motion seen
    is the bridge's command).
    """

    def __init__(self, port, pose_mm=(500.0, 0.0, 400.0)):
        from abb_robot_client._egm_protobuf import egm_pb2
        self.pb = egm_pb2
        self.port = port
        self.pose = pose_mm
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(('127.0.0.1', 0))
        self.sock.settimeout(0.02)
        self.seq = 0
        self.replies = []
        self.count = 0
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def robot_packet(self, offset_mm=(0.0, 0.0, 0.0), seqno=None):
        """A serialised EgmRobot at the robot's pose (+ offset); own seqno unless given."""
        pb = self.pb
        m = pb.EgmRobot()
        if seqno is None:
            self.seq += 1
            seqno = self.seq
        m.header.seqno = seqno
        m.header.tm = seqno * 4
        m.header.mtype = pb.EgmHeader.MSGTYPE_DATA
        c = m.feedBack.cartesian
        c.pos.x, c.pos.y, c.pos.z = np.add(self.pose, offset_mm)
        c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3 = 1.0, 0.0, 0.0, 0.0
        m.planned.cartesian.CopyFrom(c)
        m.motorState.state = pb.EgmMotorState.MOTORS_ON
        m.mciState.state = pb.EgmMCIState.MCI_RUNNING
        m.rapidExecState.state = pb.EgmRapidCtrlExecState.RAPID_RUNNING
        return m.SerializeToString()

    def _run(self):
        while not self._stop.is_set():
            self.sock.sendto(self.robot_packet(), ('127.0.0.1', self.port))
            try:
                data, _ = self.sock.recvfrom(65536)
            except (socket.timeout, OSError):
                continue
            s = self.pb.EgmSensor()
            try:
                s.ParseFromString(data)
            except Exception:
                continue
            p = s.planned.cartesian.pos
            with self.cond:
                # a perfect robot: it reaches each commanded position by the next cycle
                self.pose = (p.x, p.y, p.z)
                self.replies.append((p.x, p.y, p.z))
                del self.replies[:-2000]
                self.count += 1
                self.cond.notify_all()
            self._stop.wait(0.004)

    def last(self, n):
        """The last n commanded positions (n x 3, mm), None before any reply."""
        with self.lock:
            r = self.replies[-n:]
        return np.asarray(r) if r else None

    def since(self, count):
        """Commanded positions of the replies after the first `count` (k x 3, mm)."""
        with self.lock:
            k = self.count - count
            r = self.replies[-k:] if 0 < k <= len(self.replies) else \
                (self.replies if k > 0 else [])
        return np.asarray(r).reshape(-1, 3)

    def wait_replies(self, n, timeout):
        """Wait for n more replies (False after `timeout` s)."""
        with self.cond:
            goal = self.count + n
            return self.cond.wait_for(lambda: self.count >= goal, timeout)

    def wait_settled(self, timeout, n=10):
        """Wait until the last n replies command the same position."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.wait_replies(n, 1.0)
            r = self.last(n)
            if r is not None and len(r) == n and np.ptp(r, axis=0).max() == 0.0:
                return True
        return False

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


class EgmBridgeInputs(TwistInputs):
    """egm_bridge: cmd_vel and EGM datagrams; no motion from NaN/inf, bad packets ignored."""

    node, pkg, exe = 'egm_bridge', 'slvs_servo', 'egm_bridge'
    node_input = 'cmd_vel + EGM datagrams'

    def __init__(self):
        from slvs_bringup.bringup import free_udp_port
        self.port = free_udp_port()
        self.params = {'port': self.port, 'controller_address': '127.0.0.1'}

    def setup(self, peer):
        super().setup(peer)
        self.ctrl = _FakeController(self.port)
        self.junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.junk.bind(('127.0.0.1', 0))
        self.armed = False
        self._kind = ''
        self._ref0 = None

    def kinds(self):
        k = super().kinds()
        good = self.ctrl.robot_packet

        def random_bytes(rng, k):
            return [('udp', rng.integers(0, 256, int(rng.integers(0, 600)),
                                         dtype=np.uint8).tobytes())]

        def truncated(rng, k):
            p = good()
            return [('udp', p[:int(rng.integers(0, len(p)))])]

        def foreign(rng, k):
            # a valid packet from another port, 5 mm off, restarting the sequence numbers
            return [('udp', good(offset_mm=(5.0, 0.0, 0.0), seqno=1 + k % 3))]

        k.update({'udp_random': random_bytes, 'udp_truncated': truncated,
                  'udp_foreign': foreign})
        return k

    def send(self, item):
        if isinstance(item, tuple):
            self.junk.sendto(item[1], ('127.0.0.1', self.port))
        else:
            super().send(item)

    def check(self, seq):
        """Replies keep coming; a small valid twist moves the reference; zero holds it."""
        self.armed = False
        try:
            if not self.ctrl.wait_replies(3, self.check_timeout):
                self.why = 'no EgmSensor replies'
                return False
            before = self.ctrl.last(1)
            deadline = time.monotonic() + self.check_timeout
            moved = False
            while time.monotonic() < deadline and not moved:
                self.pub.publish(self.twist([0.005, 0, 0, 0, 0, 0]))
                self.ctrl.wait_replies(3, 1.0)
                now = self.ctrl.last(1)
                moved = before is not None and now is not None and \
                    abs(now[0][0] - before[0][0]) > 1e-3
            self.pub.publish(self.twist(np.zeros(6)))
            self.why = f'moved {moved}'
            return moved
        except Exception as exc:
            self.why = repr(exc)
            return False

    # kinds after which the commanded reference must not have moved at all (non-finite
    # Twists and bad datagrams; a huge finite Twist is clipped to the speed limits and
    # moves, as egm_core documents)
    FROZEN = ('nan_inf', 'mixed', 'udp_random', 'udp_truncated', 'udp_foreign')

    def arm(self):
        """Wait until the reference is at rest (the stop ramp is over), then watch it."""
        self.ctrl.wait_settled(self.check_timeout)
        self._ref0 = self.ctrl.last(1)
        self._n0 = self.ctrl.count
        self.armed = True

    def unsafe(self):
        """1 when the reference moved by more than 1 um during a burst of only bad input."""
        self.ctrl.wait_replies(10, 2.0)
        if self._kind not in self.FROZEN or self._ref0 is None:
            return 0
        moved = self.ctrl.since(self._n0)
        if not len(moved):
            return 0
        return int(np.abs(moved - self._ref0[0]).max() > 1e-3)

    def close(self):
        if hasattr(self, 'ctrl'):
            self.ctrl.close()
            self.junk.close()


def all_targets():
    """Every node input the harness knows (constructed fresh)."""
    return [DecoderFrames(), ExtractorInputs(), ServoInputs(), EgmBridgeInputs(),
            SimCameraTwist()]


def run_target(target, per_kind=None, seed=0, kinds=None, log=None, per_input=None):
    """Fuzz one target; returns its rows of the table.

    per_kind : inputs (messages, datagrams or requests) per mutation kind, in bursts;
        or per_input: inputs for the whole node input, spread evenly over its kinds.
    """
    from slvs_bringup.testing import NodeProcess, RosPeer
    rng = np.random.default_rng(seed)
    rows = []
    proc = NodeProcess(target.pkg, target.exe, params=dict(target.params))
    peer = RosPeer(f'fuzz_{target.node}')
    try:
        target.setup(peer)
        target.ready(30.0)
        if not target.check(0):
            raise RuntimeError(f'{target.node}: the valid input fails before any fuzz '
                               f'(log: {proc.output()[-2000:]})')
        mutations = target.kinds()
        if per_kind is None:
            per_kind = math.ceil(per_input / len(mutations))
        for n, (kind, make) in enumerate(mutations.items()):
            if kinds and kind not in kinds:
                continue
            row = Row(target.node, target.node_input, kind)
            target._kind = kind
            target.arm()
            k = 0
            while row.inputs < per_kind:
                items = make(rng, k)
                for item in items:
                    target.send(item)
                row.inputs += len(items)
                k += 1
            row.unsafe += target.unsafe()
            handled = target.check(n + 1)        # also lets the burst's effects show
            if not proc.alive():
                row.crashes += 1
                row.detail = proc.output()[-1500:]
                proc.stop()
                proc = NodeProcess(target.pkg, target.exe, params=dict(target.params))
                target.ready(30.0)
                handled = target.check(n + 1)
            if handled:
                row.recovered += 1
            else:
                row.hangs += 1
            if log:
                log(f'{target.node} {kind}: {row} {getattr(target, "why", "")}')
            rows.append(row)
    finally:
        target.close()
        peer.close()
        proc.stop()
    return rows
