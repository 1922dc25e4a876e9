"""The SLVS project command (`./slvs ...`): what ros2cli would do, for a machine without it.

Usage::

    slvs run PKG EXE [ARGS ...]          start a node exactly as `ros2 run PKG EXE` would
    slvs topic list [-t]                 topics on the graph (with types)
    slvs topic echo TOPIC [TYPE]         print messages as YAML (--once, --count N)
    slvs topic hz TOPIC [TYPE]           message rate
    slvs node list                       nodes on the graph
    slvs bag ...                         record / inspect rosbag2 MCAP bags (slvs_bringup.recorder)
    slvs demo [ARGS ...]                 the closed-loop demo in simulation (slvs_bringup.demo)
    slvs bench [NAME ...]                run bench/bench_NAME.py (all when none given)
"""

import argparse
import glob
import os
import sys
import time


def _exec_node(pkg, exe, args):
    from slvs_bringup.testing import executable_path
    try:
        path = executable_path(pkg, exe)
    except (FileNotFoundError, LookupError, KeyError) as exc:
        from ament_index_python.packages import PackageNotFoundError
        if isinstance(exc, PackageNotFoundError):
            print(f'slvs run: package {pkg!r} not found', file=sys.stderr)
        else:
            print(f'slvs run: {exc}', file=sys.stderr)
        return 1
    os.execv(path, [path, *args])


class _GraphNode:
    """A short-lived node on its own context for graph queries and echo."""

    def __init__(self, name='slvs_cli'):
        import rclpy
        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=['--ros-args', '--disable-rosout-logs'])
        self.node = rclpy.create_node(f'{name}_{os.getpid()}', context=self.context,
                                      start_parameter_services=False)
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def close(self):
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def _topic_type(g, topic, timeout):
    end = time.monotonic() + timeout
    while True:
        for name, types in g.node.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        if time.monotonic() > end:
            return None
        g.spin_for(0.1)


def cmd_topic(ns):
    from slvs_bringup import graph
    g = _GraphNode()
    try:
        if ns.action == 'list':
            g.spin_for(ns.spin_time)
            for name, types in sorted(g.node.get_topic_names_and_types()):
                print(f'{name} [{", ".join(types)}]' if ns.show_types else name)
            return 0
        topic = ns.topic if ns.topic.startswith('/') else '/' + ns.topic
        type_name = ns.type or _topic_type(g, topic, ns.timeout)
        if type_name is None:
            print(f'slvs topic: no publisher of {topic} appeared within {ns.timeout} s; '
                  f'give the type to subscribe anyway', file=sys.stderr)
            return 1
        try:
            msg_type = graph.message_type(type_name)
        except ValueError as exc:
            print(f'slvs topic: {exc}', file=sys.stderr)
            return 1
        received = []

        def on_msg(msg):
            received.append(time.monotonic())
            if ns.action == 'echo':
                print(graph.message_to_yaml(msg, None if ns.full else 32), end='')
                print('---', flush=True)

        g.spin_for(0.2)  # let discovery see the publishers' QoS before choosing ours
        g.node.create_subscription(msg_type, topic, on_msg, graph.qos_for_topic(g.node, topic))
        limit = 1 if ns.once else ns.count
        end = time.monotonic() + ns.timeout if ns.timeout_total else None
        last_report = time.monotonic()
        while (not limit or len(received) < limit) and (end is None or time.monotonic() < end):
            g.executor.spin_once(timeout_sec=0.1)
            if ns.action == 'hz' and time.monotonic() - last_report >= 1.0 and len(received) > 1:
                span = received[-1] - received[0]
                print(f'average rate: {(len(received) - 1) / span:.3f} Hz '
                      f'({len(received)} messages)', flush=True)
                last_report = time.monotonic()
        if limit and len(received) < limit:
            print(f'slvs topic: {len(received)} of {limit} messages within {ns.timeout} s',
                  file=sys.stderr)
            return 1
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        g.close()


def cmd_node(ns):
    g = _GraphNode()
    try:
        g.spin_for(ns.spin_time)
        own = g.node.get_name()
        for name, namespace in sorted(g.node.get_node_names_and_namespaces()):
            if name == own:
                continue
            print(f'{namespace.rstrip("/")}/{name}')
        return 0
    finally:
        g.close()


def cmd_bench(names):
    import subprocess
    root = os.environ.get('SLVS_ROOT', os.getcwd())
    scripts = sorted(glob.glob(os.path.join(root, 'bench', 'bench_*.py')))
    if names:
        wanted = {f'bench_{n}.py' if not n.startswith('bench_') else n for n in names}
        wanted = {w if w.endswith('.py') else w + '.py' for w in wanted}
        scripts = [s for s in scripts if os.path.basename(s) in wanted]
        if not scripts:
            print(f'slvs bench: no bench/bench_<name>.py for {names}', file=sys.stderr)
            return 1
    code = 0
    for s in scripts:
        print(f'== {os.path.relpath(s, root)}', flush=True)
        code |= subprocess.call([sys.executable, s])
    return code


def build_parser():
    p = argparse.ArgumentParser(prog='slvs', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest='command', required=True)

    r = sub.add_parser('run', help='start a node as `ros2 run` would')
    r.add_argument('package')
    r.add_argument('executable')
    r.add_argument('args', nargs=argparse.REMAINDER)

    t = sub.add_parser('topic', help='list, echo or measure topics')
    tsub = t.add_subparsers(dest='action', required=True)
    tl = tsub.add_parser('list')
    tl.add_argument('-t', '--show-types', action='store_true')
    tl.add_argument('--spin-time', type=float, default=3.0,
                    help='seconds to wait for discovery (default 3)')
    for action in ('echo', 'hz'):
        te = tsub.add_parser(action)
        te.add_argument('topic')
        te.add_argument('type', nargs='?', help='pkg/msg/Type (default: from the graph)')
        te.add_argument('--once', action='store_true', help='exit after the first message')
        te.add_argument('--count', type=int, default=0, help='exit after N messages')
        te.add_argument('--timeout', type=float, default=10.0,
                        help='seconds to wait for the topic to appear (default 10)')
        te.add_argument('--timeout-total', action='store_true',
                        help='also stop after --timeout seconds of echoing')
        te.add_argument('--full', action='store_true', help='print long arrays in full')

    n = sub.add_parser('node', help='list nodes')
    nsub = n.add_subparsers(dest='action', required=True)
    nl = nsub.add_parser('list')
    nl.add_argument('--spin-time', type=float, default=3.0,
                    help='seconds to wait for discovery (default 3)')

    b = sub.add_parser('bench', help='run benchmarks under bench/')
    b.add_argument('names', nargs='*')
    return p


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in ('demo', 'bag'):
        import importlib
        module = importlib.import_module(
            'slvs_bringup.demo' if argv[0] == 'demo' else 'slvs_bringup.recorder')
        return module.main(argv[1:])
    if argv and argv[0] == 'run':
        if len(argv) < 3:
            print('usage: slvs run PACKAGE EXECUTABLE [ARGS ...]', file=sys.stderr)
            return 2
        return _exec_node(argv[1], argv[2], argv[3:])
    if not argv or argv[0] in ('help', '-h', '--help'):
        build_parser().print_help()
        return 0
    ns = build_parser().parse_args(argv)
    if ns.command == 'topic':
        return cmd_topic(ns)
    if ns.command == 'node':
        return cmd_node(ns)
    if ns.command == 'bench':
        return cmd_bench(ns.names)
    return 2


if __name__ == '__main__':
    sys.exit(main())
