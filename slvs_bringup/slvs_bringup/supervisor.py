"""Start a set of nodes and watch them: each in its own process, or all composed in one.

- Processes: every node runs as `ros2 run` would start it, the installed executable
  install/<pkg>/lib/<pkg>/<exe> with `--ros-args --params-file <yaml>` (one generated
  params file per node in the run folder), its output prefixed with the node name on the
  terminal and kept in <run>/logs/<name>.log.
- Composed: the node classes are imported and built with `parameter_overrides` in this
  process (no inter-process copies of large images), each node with the executor its
  `ros2 run` process has (`slvs_phase.ros.executor.node_executor`) spinning in a thread of
  its own. One executor for all nodes was slower than the separate processes (issue 15:
  rclpy's executor rebuilds the wait set of every entity it holds on each pass, and every
  callback of any node woke it, so its thread held the GIL the decoder and the extractor
  need).

A node that exits while the graph should run is reported; the supervisor then stops the
robot (a zero Twist on cmd_vel, repeated for `stop_time` s, on a private context) and, by
default, shuts the rest of the graph down. Ctrl-C stops every node with SIGINT (then
SIGTERM / SIGKILL after a grace time) and reports the exit codes.
"""

from dataclasses import dataclass, field
import importlib
import os
import signal
import subprocess
import sys
import threading
import time

import yaml


@dataclass
class NodeSpec:
    """How to start one node.

    Attributes
    ----------
    package, executable : str
        As for `ros2 run`.
    node_class : str
        'module:Class' of the node, for composition.
    name : str
        The node's name (its parameter section is /<namespace>/<name>).
    params : dict
        Parameters (nested dicts allowed; flattened with '.').
    ros_args : list of str
        Extra arguments after --ros-args (remappings).
    """

    package: str
    executable: str
    node_class: str
    name: str
    params: dict = field(default_factory=dict)
    ros_args: list = field(default_factory=list)


def _plain(v):
    """Parameter values as plain Python types (numpy scalars and arrays to floats / lists)."""
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if hasattr(v, 'tolist'):
        return v.tolist()
    return v


def flatten_params(d, prefix=''):
    """{'a': {'b': 1}} -> {'a.b': 1} (ROS parameter names)."""
    out = {}
    for k, v in d.items():
        key = f'{prefix}{k}'
        if isinstance(v, dict):
            out.update(flatten_params(v, key + '.'))
        else:
            out[key] = _plain(v)
    return out


def params_for_node(yaml_docs, name, namespace='slvs'):
    """The parameters a node named `name` in `namespace` takes from ROS params-file dicts.

    Sections apply in the order '/**', '/<ns>/**', '<name>', '/<ns>/<name>' (later wins),
    as rcl does for one file; later documents override earlier ones.
    """
    keys = ['/**', f'/{namespace}/**', name, f'{namespace}/{name}', f'/{namespace}/{name}']
    out = {}
    for doc in yaml_docs:
        if not doc:
            continue
        if not isinstance(doc, dict):
            raise ValueError('a parameters file must be a mapping of node names')
        for k in keys:
            sec = doc.get(k)
            if isinstance(sec, dict):
                out.update(flatten_params(sec.get('ros__parameters', {}) or {}))
    return out


def load_params_files(paths):
    docs = []
    for p in paths:
        try:
            with open(p) as f:
                docs.append(yaml.safe_load(f))
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f'cannot read parameters file {p}: {exc}') from exc
    return docs


def executable_path(pkg, exe):
    from ament_index_python.packages import get_package_prefix
    path = os.path.join(get_package_prefix(pkg), 'lib', pkg, exe)
    if not os.access(path, os.X_OK):
        raise FileNotFoundError(f'no executable {exe!r} in package {pkg!r} ({path}); run '
                                f'scripts/bootstrap.sh')
    return path


def _log_tail(path, chars=8000):
    """The last `chars` characters of the log at `path` ('' if it cannot be read)."""
    try:
        with open(path, 'rb') as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - chars))
            return f.read().decode(errors='replace')
    except OSError:
        return ''


class _Child:
    def __init__(self, spec, cmd, env, log_path, echo):
        self.spec = spec
        self.log_path = log_path
        self.log = open(log_path, 'wb')
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     env=env, start_new_session=True)
        self.echo = echo
        self.thread = threading.Thread(target=self._pump, daemon=True)
        self.thread.start()

    def _pump(self):
        prefix = f'[{self.spec.name}] '.encode()
        for line in iter(self.proc.stdout.readline, b''):
            self.log.write(line)
            self.log.flush()
            if self.echo:
                sys.stdout.buffer.write(prefix + line)
                sys.stdout.flush()
        self.proc.stdout.close()

    def close(self):
        self.thread.join(5.0)
        self.log.close()


class Supervisor:
    """Run `specs` as processes (`composed=False`) or composed in this process.

    Parameters
    ----------
    specs : list of NodeSpec
    run_dir : str
        Where params files and logs go.
    composed : bool
        One process (each node's executor in a thread of its own) instead of one process
        per node.
    echo : bool
        Print the children's output with a [name] prefix.
    on_death : {'shutdown', 'keep'}
        After a node died and the robot was stopped: stop the others, or keep them.
    stop_time : float
        Seconds of zero Twist on cmd_vel after a death.
    """

    def __init__(self, specs, run_dir, composed=False, echo=True, on_death='shutdown',
                 stop_time=0.5, namespace='slvs', log=print):
        if on_death not in ('shutdown', 'keep'):
            raise ValueError(f"on_death must be 'shutdown' or 'keep', got {on_death!r}")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f'node names must be unique, got {names}')
        self.specs = list(specs)
        self.run_dir = os.path.abspath(run_dir)
        self.composed = composed
        self.echo = echo
        self.on_death = on_death
        self.stop_time = stop_time
        self.namespace = namespace
        self.log = log
        self.children = {}
        self.dead = []
        self._stopping = False
        #: {name: the end of its log} for every node whose shutdown status was not 0 (one
        #: that needed SIGTERM / SIGKILL has its SIGUSR1 stacks there)
        self.forced_stops = {}
        self._executors = []
        self._nodes = []
        self._context = None
        self._spin_threads = []
        self._spin_error = None
        self._stop_peer = None
        self._stop_pub = None
        os.makedirs(os.path.join(self.run_dir, 'logs'), exist_ok=True)
        os.makedirs(os.path.join(self.run_dir, 'params'), exist_ok=True)

    # -- start -------------------------------------------------------------------------
    def params_file(self, spec):
        path = os.path.join(self.run_dir, 'params', f'{spec.name}.yaml')
        with open(path, 'w') as f:
            section = {'ros__parameters': flatten_params(spec.params)}
            yaml.safe_dump({f'/{self.namespace}/{spec.name}': section}, f)
        return path

    def start(self):
        """Start every node; on a failure the ones already started are stopped again."""
        try:
            self._open_stop_publisher()
            if self.composed:
                self._start_composed()
            else:
                env = dict(os.environ, PYTHONUNBUFFERED='1')
                for spec in self.specs:
                    cmd = [executable_path(spec.package, spec.executable), '--ros-args',
                           '--params-file', self.params_file(spec), *spec.ros_args]
                    log_path = os.path.join(self.run_dir, 'logs', f'{spec.name}.log')
                    self.children[spec.name] = _Child(spec, cmd, env, log_path, self.echo)
        except BaseException:
            self.shutdown()
            raise
        return self

    def _start_composed(self):
        import rclpy
        from rclpy.parameter import Parameter
        from slvs_phase.ros.executor import node_executor
        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        for spec in self.specs:
            module, _, cls_name = spec.node_class.partition(':')
            cls = getattr(importlib.import_module(module), cls_name)
            overrides = [Parameter(k, value=v) for k, v in flatten_params(spec.params).items()]
            kwargs = {'context': self._context, 'parameter_overrides': overrides}
            if spec.ros_args:
                kwargs['cli_args'] = ['--ros-args', *spec.ros_args]
            node = cls(**kwargs)
            self._nodes.append(node)
            executor = node_executor(cls, self._context)
            executor.add_node(node)
            self._executors.append(executor)
        for spec, executor in zip(self.specs, self._executors):
            t = threading.Thread(target=self._spin, args=(executor,), daemon=True,
                                 name=f'spin-{spec.name}')
            self._spin_threads.append(t)
            t.start()

    def _spin(self, executor):
        from rclpy.executors import ExternalShutdownException
        try:
            executor.spin()
        except ExternalShutdownException:
            pass
        except Exception as exc:  # a node raised out of a callback: that node is dead
            # rclpy 7.1's Executor.shutdown destroys its guard condition without waiting for
            # running callbacks, which then raise InvalidHandle here: not a node's failure
            if not (self._stopping and type(exc).__name__ == 'InvalidHandle'):
                self._spin_error = self._spin_error or exc

    # -- watch ---------------------------------------------------------------------------
    def poll(self):
        """Report the nodes that died since the last poll; returns their names."""
        died = []
        if self.composed:
            if self._spin_error is not None and 'composed' not in self.dead:
                died.append('composed')
                self.log(f'[supervisor] the composed process failed: {self._spin_error!r}')
        else:
            for name, ch in self.children.items():
                code = ch.proc.poll()
                if code is not None and name not in self.dead:
                    died.append(name)
                    self.log(f'[supervisor] node {name} exited with code {code}; last output '
                             f'in {ch.log.name}')
        self.dead.extend(died)
        return died

    def alive(self):
        if self.composed:
            return bool(self._spin_threads) and all(t.is_alive() for t in self._spin_threads)
        return {n: ch.proc.poll() is None for n, ch in self.children.items()}

    def wait_for_nodes(self, timeout=30.0):
        """Wait until every node is on the ROS graph; raises TimeoutError naming the missing."""
        from slvs_bringup import rosutil
        want = {f'/{self.namespace}/{s.name}' for s in self.specs}
        with rosutil.GraphPeer('slvs_supervisor_probe') as peer:
            deadline = time.monotonic() + timeout
            while True:
                have = {f'{ns.rstrip("/")}/{n}'
                        for n, ns in peer.node.get_node_names_and_namespaces()}
                missing = want - have
                if not missing:
                    return
                if self.poll():
                    raise RuntimeError(f'node(s) {self.dead} died during start-up')
                if time.monotonic() > deadline:
                    raise TimeoutError(f'nodes not on the graph after {timeout} s: '
                                       f'{sorted(missing)}')
                time.sleep(0.1)

    def _open_stop_publisher(self):
        """Make the cmd_vel publisher of `stop_robot` (at start: discovered when needed)."""
        from geometry_msgs.msg import Twist
        from slvs_bringup import rosutil
        if self._stop_peer is None:
            self._stop_peer = rosutil.GraphPeer(f'slvs_supervisor_{os.getpid()}',
                                                self.namespace, threads=1)
            self._stop_pub = self._stop_peer.node.create_publisher(Twist, 'cmd_vel', 10)

    def stop_robot(self):
        """Publish a zero Twist on cmd_vel for `stop_time` s (private context)."""
        from geometry_msgs.msg import Twist
        self._open_stop_publisher()
        end = time.monotonic() + self.stop_time
        while time.monotonic() < end:
            self._stop_pub.publish(Twist())
            time.sleep(0.02)
        self.log('[supervisor] robot stopped: zero Twist sent on cmd_vel')

    def run(self, should_stop=None, interval=0.1):
        """Watch until Ctrl-C, `should_stop()` or a death (with on_death='shutdown').

        Returns 0 after a clean run, 1 when a node died.
        """
        try:
            while True:
                died = self.poll()
                if died:
                    self.stop_robot()
                    if self.on_death == 'shutdown':
                        return 1
                if should_stop is not None and should_stop():
                    return 1 if self.dead else 0
                if not self.composed and self.dead and all(
                        ch.proc.poll() is not None for ch in self.children.values()):
                    return 1
                time.sleep(interval)
        except KeyboardInterrupt:
            return 1 if self.dead else 0

    # -- stop ----------------------------------------------------------------------------
    def shutdown(self, timeout=10.0):
        """SIGINT every node (SIGTERM, SIGKILL after `timeout`); returns {name: exit code}."""
        if self._stopping:
            return {}
        self._stopping = True
        codes = {}
        if self._stop_peer is not None:
            self._stop_peer.close()
        if self.composed:
            import rclpy
            if self._context is not None:
                # executor first, then the nodes (their worker threads still publish), then
                # the context: shutting the context down first left pending futures and
                # workers publishing on an invalid context
                for executor in self._executors:
                    executor.shutdown(timeout_sec=2.0)
                for t in self._spin_threads:
                    t.join(timeout)
                for node in self._nodes:
                    node.destroy_node()
                rclpy.try_shutdown(context=self._context)
            return {'composed': 1 if self._spin_error else 0}
        for ch in self.children.values():
            if ch.proc.poll() is None:
                ch.proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for name, ch in self.children.items():
            for sig in (None, signal.SIGTERM, signal.SIGKILL):
                if sig is not None and ch.proc.poll() is None:
                    if sig == signal.SIGTERM:
                        # run_node prints every thread's stack on SIGUSR1: the log says
                        # where the node hangs
                        ch.proc.send_signal(signal.SIGUSR1)
                    self.log(f'[supervisor] {name} ignored the previous signal; sending '
                             f'{signal.Signals(sig).name} (its stacks: {ch.log_path})')
                    ch.proc.send_signal(sig)
                try:
                    ch.proc.wait(max(0.1, deadline - time.monotonic()) if sig is None else 5)
                    break
                except subprocess.TimeoutExpired:
                    continue
            codes[name] = ch.proc.returncode
            ch.close()
            if ch.proc.returncode != 0:
                self.forced_stops[name] = _log_tail(ch.log_path)
        return codes

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.shutdown()
