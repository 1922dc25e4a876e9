"""Record topics to a rosbag2 MCAP bag with the `rosbags` library; inspect and repair bags.

`./slvs bag record [-o BAG] TOPIC[:TYPE] ... | --all`, `./slvs bag info BAG`,
`./slvs bag echo BAG TOPIC`, `./slvs bag repair BAG`.

Messages arrive through raw (serialized CDR) subscriptions and go to the bag unchanged,
stamped with the receive time. The bag is a rosbag2 version 9 bag with MCAP storage, so
`ros2 bag play` / `ros2 bag info` on a full ROS install read it; every channel carries its
message definition (the .msg files of slvs_msgs from the ament index, the standard ones
from rosbags' Jazzy type store) and its RIHS01 type hash.

QoS: each topic is subscribed with a profile compatible with its publishers (best effort if
any publisher is, transient local if all are, so latched topics such as camera_info are
recorded whichever starts first, the recorder or the graph); when publishers appear or
change, the subscription is re-made to match (a latched message re-delivered by that is
written once). Every publisher's offered QoS goes into the bag (MCAP channel metadata and
metadata.yaml `offered_qos_profiles`, as rosbag2 writes them), so `ros2 bag play` can
re-latch. Action topics (`<action>/_action/feedback` and `status`) are recorded with their
definitions. SIGINT and SIGTERM close the bag cleanly in any process state (also when a
script starts the recorder in the background, where SIGINT arrives ignored); the bag's
`custom_data` says how the recording ended and `info` prints it.

Interruptions: the recorder closes the current MCAP chunk every `chunk_period` seconds
and flushes it to disk. A recorder killed without cleanup leaves an MCAP file without its
summary and no metadata.yaml; `repair` (run automatically by info / echo) keeps every
complete chunk and rewrites a proper bag, so the bag is readable up to its last chunk.
"""

import argparse
import collections
import glob
import hashlib
import os
import re
import shutil
import signal
import struct
import sys
import tempfile
import threading
import time

_MAGIC = b'\x89MCAP0\r\n'
_BUILTIN_TYPES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
                  'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}
_ACTION_PARTS = ('Goal', 'Result', 'Feedback')


def slvs_msg_dirs(kind='msg'):
    """Folders of .msg (or .action: kind='action') files of the SLVS interface packages."""
    from ament_index_python.packages import get_package_share_directory, PackageNotFoundError
    out = []
    for pkg in ('slvs_msgs',):
        try:
            d = os.path.join(get_package_share_directory(pkg), kind)
        except PackageNotFoundError:
            continue
        if os.path.isdir(d):
            out.append((pkg, d))
    return out


def _qualify(text, pkg):
    """Field types of a .action part made absolute ('ServoFeatures' -> 'pkg/ServoFeatures').

    A relative type inside pkg/action/X would otherwise resolve to pkg/action/Type.
    """
    out = []
    for line in text.splitlines():
        m = re.match(r'^(\s*)([A-Za-z]\w*)(\S*)(\s.*)?$', line)
        if m and m.group(2) not in _BUILTIN_TYPES and not m.group(3).startswith('/'):
            line = f'{m.group(1)}{pkg}/{m.group(2)}{m.group(3)}{m.group(4) or ""}'
        out.append(line)
    return '\n'.join(out)


def action_types(text, pkg, name):
    """Type definitions (rosbags) of an action's parts and of its feedback topic's message.

    `text` is the .action file; returns {'pkg/action/Name_Goal': ..., '_Result', '_Feedback',
    '_FeedbackMessage'} (the feedback topic carries Name_FeedbackMessage: the goal id and
    the feedback, as rosidl generates it).
    """
    from rosbags.typesys import get_types_from_msg
    parts = re.split(r'^---[ \t]*$', text, flags=re.M)
    if len(parts) != 3:
        raise ValueError(f'{pkg}/action/{name}: expected 3 parts separated by ---, '
                         f'found {len(parts)}')
    out = {}
    for part, body in zip(_ACTION_PARTS, parts):
        out.update(get_types_from_msg(_qualify(body, pkg), f'{pkg}/action/{name}_{part}'))
    out.update(get_types_from_msg(
        f'unique_identifier_msgs/UUID goal_id\n{pkg}/action/{name}_Feedback feedback',
        f'{pkg}/action/{name}_FeedbackMessage'))
    return out


def build_typestore():
    """The Jazzy type store of rosbags plus every slvs_msgs message and action."""
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    add = {}
    for pkg, d in slvs_msg_dirs():
        for f in sorted(glob.glob(os.path.join(d, '*.msg'))):
            with open(f) as fh:
                add.update(get_types_from_msg(fh.read(), f'{pkg}/msg/{os.path.basename(f)[:-4]}'))
    store.register(add)
    for pkg, d in slvs_msg_dirs('action'):
        for f in sorted(glob.glob(os.path.join(d, '*.action'))):
            with open(f) as fh:
                store.register(action_types(fh.read(), pkg, os.path.basename(f)[:-7]))
    return store


def message_definition(store, msgtype):
    """(ros2msg definition text, RIHS01 hash) of `msgtype` as rosbag2 stores them.

    rosbags generates definitions for 'pkg/msg/Type' names only; an action type is
    generated under a stand-in msg name and the names put back.
    """
    rihs01 = store.hash_rihs01(msgtype)
    if '/msg/' in msgtype:
        return store.generate_msgdef(msgtype, ros_version=2)[0], rihs01
    shadow = {}
    for name, fields in store.fielddefs.items():
        if '/action/' in name:
            consts, items = fields
            shadow[name.replace('/action/', '/msg/')] = (consts, [
                (n, _shadow_desc(d)) for n, d in items])
    store.register(shadow)
    text = store.generate_msgdef(msgtype.replace('/action/', '/msg/'), ros_version=2)[0]
    pkg = msgtype.split('/')[0]
    return re.sub(rf'\b{pkg}/(\w+_(?:{"|".join(_ACTION_PARTS)}|FeedbackMessage))\b',
                  rf'{pkg}/action/\1', text), rihs01


def _shadow_desc(desc):
    """A rosbags field description with every action type name moved to /msg/."""
    if isinstance(desc, str):
        return desc.replace('/action/', '/msg/')
    if isinstance(desc, tuple):
        return tuple(_shadow_desc(d) for d in desc)
    return desc


def offered_qos(info):
    """A publisher's QoS (rclpy TopicEndpointInfo) as a rosbags Qos for the bag metadata."""
    from rosbags.rosbag2.metadata import (Qos, QosDurability, QosHistory, QosLiveliness,
                                          QosReliability, QosTime)
    q = info.qos_profile

    def enum(cls, policy):
        try:
            return cls[policy.name.upper()]
        except KeyError:
            return cls.UNKNOWN

    def dur(d):
        ns = d.nanoseconds
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)
    return Qos(enum(QosHistory, q.history), int(q.depth),
               enum(QosReliability, q.reliability), enum(QosDurability, q.durability),
               dur(q.deadline), dur(q.lifespan), enum(QosLiveliness, q.liveliness),
               dur(q.liveliness_lease_duration), bool(q.avoid_ros_namespace_conventions))


def _msgtype(name):
    """'pkg/msg/Type' from 'pkg/Type' or 'pkg/msg/Type'."""
    parts = name.split('/')
    return f'{parts[0]}/msg/{parts[1]}' if len(parts) == 2 else name


class BagRecorder:
    """Record topics through raw subscriptions of `node` into a new MCAP bag at `bag_path`.

    Parameters
    ----------
    node : rclpy.node.Node
        Node that owns the subscriptions (its executor must be spun by the caller).
    bag_path : str
        Bag folder to create (must not exist).
    topics : dict
        {topic: 'pkg/msg/Type' or None}; None types are taken from the graph once a
        publisher appears (`poll_graph()` retries). Empty: record every topic seen.
    chunk_period : float
        Seconds between forced chunk flushes (the most an interruption loses).
    """

    _DEPTH = 100
    _RECENT = 32        # messages per topic remembered to drop re-delivered latched ones

    def __init__(self, node, bag_path, topics, chunk_period=1.0, typestore=None):
        from rclpy.qos import DurabilityPolicy
        from rosbags.rosbag2 import StoragePlugin, Writer
        self._transient_local = DurabilityPolicy.TRANSIENT_LOCAL
        self.node = node
        self.bag_path = os.fspath(bag_path)
        self.typestore = typestore or build_typestore()
        self.chunk_period = float(chunk_period)
        self._lock = threading.Lock()
        self._writer = Writer(self.bag_path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._pending = {self._absolute(t): ty for t, ty in topics.items()}
        self.record_all = not topics
        self._subs = {}          # topic -> (subscription, class, (reliability, durability))
        self._types = {}         # topic -> 'pkg/msg/Type'
        self._conns = {}         # topic -> rosbags Connection (made once a publisher is known)
        self._qos_seen = {}      # topic -> set of offered profiles already in the metadata
        self._recent = {}        # topic -> deque of digests of the last messages
        self._latched = {}       # topic -> a publisher is transient local
        self._skipped = set()    # topics not recordable here (warned once)
        self.counts = {}
        self._closed = False
        self._last_flush = time.monotonic()
        self.poll_graph()
        self._timer = node.create_timer(min(0.5, self.chunk_period), self._tick)

    def _absolute(self, topic):
        from rclpy.expand_topic_name import expand_topic_name
        return expand_topic_name(topic, self.node.get_name(), self.node.get_namespace())

    def poll_graph(self):
        """Subscribe to topics whose type is now known; match QoS to current publishers."""
        known = dict(self.node.get_topic_names_and_types())
        if self.record_all:
            for t in known:
                if t not in self._subs and t not in self._pending and t not in self._skipped \
                        and not t.endswith(('/rosout', '/parameter_events')):
                    self._pending[t] = None
        for topic, ty in list(self._pending.items()):
            if ty is None:
                types = known.get(topic)
                if not types:
                    continue
                ty = types[0]
            del self._pending[topic]
            self._start(topic, _msgtype(ty))
        for topic in list(self._subs):
            self._match_publishers(topic)

    def _start(self, topic, ty):
        from slvs_bringup import graph
        reason = None
        if ty not in self.typestore.fielddefs:
            reason = f'type {ty} has no message definition here'
        else:
            try:
                cls = graph.message_type(ty)
            except ValueError as exc:
                reason = str(exc)
        if reason is not None:
            self._skipped.add(topic)
            self.node.get_logger().warning(f'not recording {topic}: {reason}')
            return
        with self._lock:
            self._types[topic] = ty
            self.counts[topic] = 0
            self._recent[topic] = collections.deque(maxlen=self._RECENT)
        self._subscribe(topic, cls)
        self.node.get_logger().info(f'recording {topic} [{ty}]')

    def _subscribe(self, topic, cls):
        from slvs_bringup import graph
        qos = graph.qos_for_topic(self.node, topic, depth=self._DEPTH)
        sub = self.node.create_subscription(
            cls, topic, lambda data, t=topic: self._on_msg(t, data), qos, raw=True)
        self._subs[topic] = (sub, cls, (qos.reliability, qos.durability))

    def _match_publishers(self, topic):
        """Re-subscribe when the publishers need another QoS; note their offered profiles."""
        from slvs_bringup import graph
        infos = self.node.get_publishers_info_by_topic(topic)
        if not infos:
            return
        self._note_qos(topic, infos)
        sub, cls, policies = self._subs[topic]
        want = graph.qos_for_topic(self.node, topic, depth=self._DEPTH)
        if (want.reliability, want.durability) != policies:
            self.node.destroy_subscription(sub)
            self._subscribe(topic, cls)
            self.node.get_logger().info(
                f'{topic}: subscription re-made for its publishers '
                f'({want.reliability.name.lower()}, {want.durability.name.lower()})')

    def settled(self, topic):
        """True once `topic` (full name) is subscribed with the QoS its publishers need.

        Until then a subscription may still be re-made (a recorder that starts before it
        has discovered the publishers); a test that compares what the bag holds with what
        a probe saw waits for this first.
        """
        from slvs_bringup import graph
        if topic not in self._subs or not self.node.get_publishers_info_by_topic(topic):
            return False
        want = graph.qos_for_topic(self.node, topic, depth=self._DEPTH)
        return (want.reliability, want.durability) == self._subs[topic][2]

    def _note_qos(self, topic, infos):
        """Make the topic's connection (with the offered QoS) or add new publishers' QoS."""
        profiles = [offered_qos(i) for i in infos]
        self._latched[topic] = any(i.qos_profile.durability == self._transient_local
                                   for i in infos)
        with self._lock:
            if self._closed:
                return
            conn = self._conns.get(topic)
            if conn is None:
                self._conns[topic] = self._connect(topic, profiles)
                self._qos_seen[topic] = set(profiles)
                return
            for q in profiles:
                if q not in self._qos_seen[topic]:
                    # metadata.yaml is written from this list at close
                    conn.ext.offered_qos_profiles.append(q)
                    self._qos_seen[topic].add(q)

    def _connect(self, topic, profiles):
        ty = self._types[topic]
        msgdef, rihs01 = message_definition(self.typestore, ty)
        unique = list(dict.fromkeys(profiles))
        return self._writer.add_connection(topic, ty, msgdef=msgdef, rihs01=rihs01,
                                           offered_qos_profiles=unique)

    def _on_msg(self, topic, data):
        stamp = self.node.get_clock().now().nanoseconds
        if topic not in self._conns:
            self._note_qos(topic, self.node.get_publishers_info_by_topic(topic))
        # a latched topic's history is re-delivered when its subscription is re-made
        latched = self._latched.get(topic, False)
        digest = hashlib.blake2b(memoryview(data), digest_size=16).digest() if latched else None
        with self._lock:
            if self._closed:
                return
            if latched:
                recent = self._recent[topic]
                if digest in recent:
                    return
                recent.append(digest)
            conn = self._conns.get(topic)
            if conn is None:           # publisher gone already: record it without a profile
                conn = self._conns[topic] = self._connect(topic, [])
                self._qos_seen[topic] = set()
            self._writer.write(conn, stamp, data)
            self.counts[topic] += 1

    def _tick(self):
        self.poll_graph()
        if time.monotonic() - self._last_flush >= self.chunk_period:
            self.flush()

    def flush(self):
        """Close the current chunk and push it to disk (the interruption-safe point)."""
        with self._lock:
            if self._closed:
                return
            storage = self._writer.storage
            if storage.chunk.bio.tell():
                storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())
            self._last_flush = time.monotonic()

    def close(self, stopped_by='close'):
        """Unsubscribe and finish the bag (summary, metadata.yaml with `stopped_by`)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        # destroyed, not cancelled: a cancel racing the executor's take raises RCLError out
        # of spin (rclpy 7.1.6, ros2/rclpy#1485); a destroyed timer is skipped
        self.node.destroy_timer(self._timer)
        for sub, _, _ in self._subs.values():
            self.node.destroy_subscription(sub)
        self._writer.set_custom_data('slvs.stopped_by', str(stopped_by))
        self._writer.close()


# --- repair -------------------------------------------------------------------------------

def _read_string(b, o):
    (n,) = struct.unpack_from('<I', b, o)
    return b[o + 4:o + 4 + n].decode(), o + 4 + n


def _scan_records(data, start):
    """Complete (opcode, body) records from `start`; stops at the first truncated one."""
    o = start
    while o + 9 <= len(data):
        op = data[o]
        (n,) = struct.unpack_from('<Q', data, o + 1)
        if o + 9 + n > len(data):
            return
        yield op, data[o + 9:o + 9 + n]
        o += 9 + n


def scan_mcap(filename):
    """Schemas, channels and messages of every complete record and chunk of an MCAP file.

    Returns (schemas {id: (name, encoding, data)}, channels {id: (schema_id, topic,
    encoding, metadata dict)}, messages [(channel_id, log_time_ns, bytes)]).
    """
    from rosbags.rosbag2.storage_mcap import decompress
    with open(filename, 'rb') as f:
        data = f.read()
    if not data.startswith(_MAGIC):
        raise ValueError(f'{filename} is not an MCAP file (bad magic)')
    schemas, channels, messages = {}, {}, []

    def handle(op, body):
        if op == 0x03:
            (sid,) = struct.unpack_from('<H', body, 0)
            name, o = _read_string(body, 2)
            enc, o = _read_string(body, o)
            (n,) = struct.unpack_from('<I', body, o)
            schemas[sid] = (name, enc, body[o + 4:o + 4 + n].decode())
        elif op == 0x04:
            cid, sid = struct.unpack_from('<HH', body, 0)
            topic, o = _read_string(body, 4)
            enc, o = _read_string(body, o)
            (n,) = struct.unpack_from('<I', body, o)
            meta, m, end = {}, o + 4, o + 4 + n
            while m < end:
                k, m = _read_string(body, m)
                v, m = _read_string(body, m)
                meta[k] = v
            channels[cid] = (sid, topic, enc, meta)
        elif op == 0x05:
            cid, _, log_time, _ = struct.unpack_from('<HIQQ', body, 0)
            messages.append((cid, log_time, bytes(body[22:])))

    for op, body in _scan_records(data, len(_MAGIC)):
        if op == 0x06:
            _, _, usize, crc = struct.unpack_from('<QQQI', body, 0)
            comp, o = _read_string(body, 28)
            (n,) = struct.unpack_from('<Q', body, o)
            inner = decompress(body[o + 8:o + 8 + n], comp, usize, crc)
            for op2, body2 in _scan_records(inner, 0):
                handle(op2, body2)
        else:
            handle(op, body)
    return schemas, channels, messages


def bag_is_complete(bag_path):
    """True when the bag has metadata.yaml and its MCAP file ends with the footer magic."""
    files = glob.glob(os.path.join(bag_path, '*.mcap'))
    if not os.path.exists(os.path.join(bag_path, 'metadata.yaml')) or not files:
        return False
    for f in files:
        with open(f, 'rb') as fh:
            fh.seek(0, 2)
            if fh.tell() < 16:
                return False
            fh.seek(-8, 2)
            if fh.read() != _MAGIC:
                return False
    return True


def repair_bag(bag_path, typestore=None):
    """Rewrite an interrupted bag from its complete chunks; returns the messages kept.

    The interrupted MCAP file is kept beside the new one as `<name>.mcap.interrupted`.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.metadata import parse_qos
    bag_path = os.path.abspath(os.fspath(bag_path))
    files = glob.glob(os.path.join(bag_path, '*.mcap'))
    if len(files) != 1:
        raise ValueError(f'{bag_path}: expected one .mcap file to repair, found {len(files)}')
    schemas, channels, messages = scan_mcap(files[0])
    store = typestore or build_typestore()
    # the MCAP file is named after the bag folder: build the new bag under the same name
    tmp_root = tempfile.mkdtemp(prefix='.repair-', dir=os.path.dirname(bag_path))
    tmp = os.path.join(tmp_root, os.path.basename(bag_path))
    conns = {}
    with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for cid, (sid, topic, _, meta) in sorted(channels.items()):
            name, _, msgdef = schemas.get(sid, ('', '', ''))
            if name in store.fielddefs:
                rihs01 = store.hash_rihs01(name)
            else:
                rihs01 = 'RIHS01_' + '0' * 64
            qos = parse_qos(meta['offered_qos_profiles']) \
                if meta.get('offered_qos_profiles') else []
            conns[cid] = w.add_connection(topic, name, msgdef=msgdef, rihs01=rihs01,
                                          offered_qos_profiles=qos)
        for cid, t, data in sorted(messages, key=lambda m: m[1]):
            if cid in conns:
                w.write(conns[cid], t, data)
    old = files[0]
    os.replace(old, old + '.interrupted')
    new_mcap = glob.glob(os.path.join(tmp, '*.mcap'))[0]
    os.replace(new_mcap, os.path.join(bag_path, os.path.basename(old)))
    os.replace(os.path.join(tmp, 'metadata.yaml'), os.path.join(bag_path, 'metadata.yaml'))
    shutil.rmtree(tmp_root)
    return len(messages)


def read_bag(bag_path, topics=None):
    """Yield (topic, msgtype, timestamp ns, raw bytes) of a bag (repaired first if needed)."""
    from rosbags.rosbag2 import Reader
    if not bag_is_complete(bag_path):
        repair_bag(bag_path)
    with Reader(bag_path) as r:
        conns = [c for c in r.connections if topics is None or c.topic in topics]
        for c, t, data in r.messages(connections=conns):
            yield c.topic, c.msgtype, t, data


# --- command line --------------------------------------------------------------------------

def _cmd_record(ns):
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    topics = {}
    for spec in ns.topics:
        topic, _, ty = spec.partition(':')
        topics[topic] = ty or None
    if not topics and not ns.all:
        print('slvs bag record: name topics (TOPIC or TOPIC:pkg/msg/Type) or pass --all',
              file=sys.stderr)
        return 2
    out = ns.output or time.strftime('rosbag2_%Y_%m_%d-%H_%M_%S')
    if os.path.exists(out):
        print(f'slvs bag record: {out} exists; choose another -o', file=sys.stderr)
        return 1
    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '--disable-rosout-logs'])
    # Our own handlers for both signals: a script that starts the recorder in the background
    # hands it SIGINT ignored, and rclpy installs none for a non-default context.
    stop = threading.Event()
    stopped_by = ['duration' if ns.duration else 'close']

    def on_signal(signum, _frame):
        stopped_by[0] = signal.Signals(signum).name
        stop.set()
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = rclpy.create_node(f'slvs_bag_recorder_{os.getpid()}', namespace=ns.namespace,
                             context=context, start_parameter_services=False)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    rec = BagRecorder(node, out, topics, chunk_period=ns.chunk_period)
    print(f'recording to {out} (Ctrl-C to stop)', flush=True)
    end = time.monotonic() + ns.duration if ns.duration else None
    try:
        while not stop.is_set() and context.ok() and (end is None or time.monotonic() < end):
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        stopped_by[0] = 'SIGINT'
    finally:
        rec.close(stopped_by[0])
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    total = sum(rec.counts.values())
    print(f'wrote {total} messages on {len(rec.counts)} topics to {out} '
          f'(stopped by {stopped_by[0]})', flush=True)
    return 0


def _custom_data(bag_path):
    """The `custom_data` of a bag's metadata.yaml ({} when there is none)."""
    import yaml
    with open(os.path.join(bag_path, 'metadata.yaml')) as f:
        meta = yaml.safe_load(f) or {}
    return meta.get('rosbag2_bagfile_information', {}).get('custom_data') or {}


def _cmd_info(ns):
    from rosbags.rosbag2 import Reader
    if not bag_is_complete(ns.bag):
        print(f'{ns.bag}: interrupted bag; repairing from its complete chunks')
        kept = repair_bag(ns.bag)
        print(f'{ns.bag}: kept {kept} messages')
    with Reader(ns.bag) as r:
        print(f'bag:      {ns.bag}')
        print('storage:  mcap')
        print(f'duration: {r.duration / 1e9:.3f} s')
        print(f'messages: {r.message_count}')
        custom = _custom_data(ns.bag)
        print(f'stopped:  {custom.get("slvs.stopped_by", "unknown (no clean stop recorded)")}')
        for c in sorted(r.connections, key=lambda c: c.topic):
            has_def = 'definition' if c.msgdef.data else 'NO definition'
            qos = ', '.join(f'{q.reliability.name.lower()}/{q.durability.name.lower()}'
                            for q in c.ext.offered_qos_profiles) or 'none recorded'
            print(f'  {c.topic} [{c.msgtype}] {c.msgcount} messages, {has_def}; '
                  f'offered QoS: {qos}')
    return 0


def _cmd_echo(ns):
    from slvs_bringup import graph
    from rclpy.serialization import deserialize_message
    n = 0
    for topic, ty, t, data in read_bag(ns.bag, [ns.topic]):
        msg = deserialize_message(bytes(data), graph.message_type(ty))
        print(f'# t = {t / 1e9:.6f} s')
        print(graph.message_to_yaml(msg, None if ns.full else 32), end='')
        print('---')
        n += 1
        if ns.count and n >= ns.count:
            break
    if n == 0:
        print(f'slvs bag echo: no messages on {ns.topic} in {ns.bag}', file=sys.stderr)
        return 1
    return 0


def _cmd_repair(ns):
    if bag_is_complete(ns.bag) and not ns.force:
        print(f'{ns.bag} is complete; nothing to repair')
        return 0
    print(f'{ns.bag}: kept {repair_bag(ns.bag)} messages')
    return 0


def build_parser():
    p = argparse.ArgumentParser(prog='slvs bag', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest='action', required=True)
    r = sub.add_parser('record', help='record topics to a new MCAP bag')
    r.add_argument('topics', nargs='*', help='TOPIC or TOPIC:pkg/msg/Type (relative to '
                   '--namespace)')
    r.add_argument('-a', '--all', action='store_true', help='record every topic seen')
    r.add_argument('-o', '--output', help='bag folder (default rosbag2_<date-time>)')
    r.add_argument('--namespace', default='slvs', help='namespace of relative topics')
    r.add_argument('--chunk-period', type=float, default=1.0,
                   help='seconds between chunk flushes (default 1)')
    r.add_argument('--duration', type=float, default=0.0, help='stop after N s (0: Ctrl-C)')
    i = sub.add_parser('info', help='topics, types, counts of a bag')
    i.add_argument('bag')
    e = sub.add_parser('echo', help='print the messages of one topic of a bag')
    e.add_argument('bag')
    e.add_argument('topic')
    e.add_argument('--count', type=int, default=0)
    e.add_argument('--full', action='store_true', help='print long arrays in full')
    rp = sub.add_parser('repair', help='rewrite an interrupted bag from its complete chunks')
    rp.add_argument('bag')
    rp.add_argument('--force', action='store_true')
    return p


def main(argv=None):
    ns = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        return {'record': _cmd_record, 'info': _cmd_info, 'echo': _cmd_echo,
                'repair': _cmd_repair}[ns.action](ns)
    except ValueError as exc:
        print(f'slvs bag {ns.action}: {exc}', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
