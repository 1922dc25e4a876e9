"""Record topics to a rosbag2 MCAP bag with the `rosbags` library; inspect and repair bags.

`./slvs bag record [-o BAG] TOPIC[:TYPE] ... | --all`, `./slvs bag info BAG`,
`./slvs bag echo BAG TOPIC`, `./slvs bag repair BAG`.

Messages arrive through raw (serialized CDR) subscriptions and go to the bag unchanged,
stamped with the receive time. The bag is a rosbag2 version 9 bag with MCAP storage, so
`ros2 bag play` / `ros2 bag info` on a full ROS install read it; every channel carries its
message definition (the .msg files of slvs_msgs from the ament index, the standard ones
from rosbags' Jazzy type store) and its RIHS01 type hash.

Interruptions: the recorder closes the current MCAP chunk every `chunk_period` seconds
and flushes it to disk. A recorder killed without cleanup leaves an MCAP file without its
summary and no metadata.yaml; `repair` (run automatically by info / echo) keeps every
complete chunk and rewrites a proper bag, so the bag is readable up to its last chunk.
"""

import argparse
import glob
import os
import shutil
import signal
import struct
import sys
import tempfile
import threading
import time

_MAGIC = b'\x89MCAP0\r\n'


def slvs_msg_dirs():
    """Folders of .msg files of the SLVS interface packages in the ament index."""
    from ament_index_python.packages import get_package_share_directory, PackageNotFoundError
    out = []
    for pkg in ('slvs_msgs',):
        try:
            d = os.path.join(get_package_share_directory(pkg), 'msg')
        except PackageNotFoundError:
            continue
        if os.path.isdir(d):
            out.append((pkg, d))
    return out


def build_typestore():
    """Build the Jazzy type store of rosbags plus every slvs_msgs message (.msg files)."""
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    add = {}
    for pkg, d in slvs_msg_dirs():
        for f in sorted(glob.glob(os.path.join(d, '*.msg'))):
            with open(f) as fh:
                add.update(get_types_from_msg(fh.read(), f'{pkg}/msg/{os.path.basename(f)[:-4]}'))
    store.register(add)
    return store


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
        publisher appears (`poll_graph()` retries).
    chunk_period : float
        Seconds between forced chunk flushes (the most an interruption loses).
    """

    def __init__(self, node, bag_path, topics, chunk_period=1.0, typestore=None):
        from rosbags.rosbag2 import StoragePlugin, Writer
        self.node = node
        self.bag_path = os.fspath(bag_path)
        self.typestore = typestore or build_typestore()
        self.chunk_period = float(chunk_period)
        self._lock = threading.Lock()
        self._writer = Writer(self.bag_path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._pending = {self._absolute(t): ty for t, ty in topics.items()}
        self.record_all = not topics
        self._subs = {}
        self._conns = {}
        self.counts = {}
        self._closed = False
        self._last_flush = time.monotonic()
        self.poll_graph()
        self._timer = node.create_timer(min(0.5, self.chunk_period), self._tick)

    def _absolute(self, topic):
        from rclpy.expand_topic_name import expand_topic_name
        return expand_topic_name(topic, self.node.get_name(), self.node.get_namespace())

    def poll_graph(self):
        """Subscribe to pending topics whose type is now known (and, with --all, new ones)."""
        from slvs_bringup import graph
        known = dict(self.node.get_topic_names_and_types())
        if self.record_all:
            for t in known:
                if t not in self._subs and t not in self._pending \
                        and not t.endswith(('/rosout', '/parameter_events')):
                    self._pending[t] = None
        for topic, ty in list(self._pending.items()):
            if ty is None:
                types = known.get(topic)
                if not types:
                    continue
                ty = types[0]
            ty = _msgtype(ty)
            del self._pending[topic]
            if ty not in self.typestore.fielddefs:
                self.node.get_logger().warning(f'not recording {topic}: type {ty} has no '
                                               f'message definition here')
                continue
            try:
                cls = graph.message_type(ty)
            except ValueError as exc:
                self.node.get_logger().warning(f'not recording {topic}: {exc}')
                continue
            with self._lock:
                self._conns[topic] = self._writer.add_connection(topic, ty,
                                                                 typestore=self.typestore)
                self.counts[topic] = 0
            qos = graph.qos_for_topic(self.node, topic, depth=100)
            self._subs[topic] = self.node.create_subscription(
                cls, topic, lambda data, t=topic: self._on_msg(t, data), qos, raw=True)
            self.node.get_logger().info(f'recording {topic} [{ty}]')

    def _on_msg(self, topic, data):
        stamp = self.node.get_clock().now().nanoseconds
        with self._lock:
            if self._closed:
                return
            self._writer.write(self._conns[topic], stamp, data)
            self.counts[topic] += 1

    def _tick(self):
        if self._pending or self.record_all:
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

    def close(self):
        """Unsubscribe and finish the bag (summary, metadata.yaml)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._timer.cancel()
        for sub in self._subs.values():
            self.node.destroy_subscription(sub)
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
    # SIGTERM closes the bag like Ctrl-C does
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown(context=context))
    node = rclpy.create_node(f'slvs_bag_recorder_{os.getpid()}', namespace=ns.namespace,
                             context=context, start_parameter_services=False)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    rec = BagRecorder(node, out, topics, chunk_period=ns.chunk_period)
    print(f'recording to {out} (Ctrl-C to stop)', flush=True)
    end = time.monotonic() + ns.duration if ns.duration else None
    try:
        while context.ok() and (end is None or time.monotonic() < end):
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rec.close()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    total = sum(rec.counts.values())
    print(f'wrote {total} messages on {len(rec.counts)} topics to {out}', flush=True)
    return 0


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
        for c in sorted(r.connections, key=lambda c: c.topic):
            has_def = 'definition' if c.msgdef.data else 'NO definition'
            print(f'  {c.topic} [{c.msgtype}] {c.msgcount} messages, {has_def}')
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
