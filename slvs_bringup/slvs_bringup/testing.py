"""Helpers for process-level tests: start nodes as `ros2 run` would, probe topics, bounded waits.

- `NodeProcess(pkg, exe, params={...})`: the installed executable in its own process,
  parameters through a temporary --params-file, output captured to a log file.
- `TopicProbe(msg_type, topic)`: a private rclpy Context spun in a background thread that
  collects messages; `wait_for(predicate, timeout)` returns the first match.
- `RosPeer()`: a private Context + node + executor thread for publishing, calling
  services and actions from a test.
- `wait_until(predicate, timeout)`: poll a condition with a bound.

Every process inherits os.environ (ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE), so a
test run stays in its own DDS domain on loopback.
"""

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

from slvs_bringup.rosutil import GraphPeer
import yaml


#: the name rmw gives an endpoint whose node it does not know yet
UNKNOWN_NODE_NAME = '_NODE_NAME_UNKNOWN_'
#: longest wait for an unnamed endpoint's node name to arrive, s
UNKNOWN_NAME_WAIT = 3.0


class WaitTimeout(AssertionError):
    """A bounded wait ran out; the message says what was awaited."""


def wait_until(predicate, timeout, interval=0.02, what='condition'):
    """Poll `predicate()` until it returns a truthy value (returned) or `timeout` s pass."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise WaitTimeout(f'timed out after {timeout} s waiting for {what}')
        time.sleep(interval)


def executable_path(pkg, exe):
    """Path of `exe` of package `pkg` in the ament index (what `ros2 run` would start)."""
    from ament_index_python.packages import get_package_prefix
    path = os.path.join(get_package_prefix(pkg), 'lib', pkg, exe)
    if not os.access(path, os.X_OK):
        raise FileNotFoundError(f'no executable {exe!r} in package {pkg!r} ({path})')
    return path


def write_params_file(params, directory=None, node='/**'):
    """A --params-file YAML for `params` (dict) applying to `node` (default: all nodes)."""
    fd, path = tempfile.mkstemp(prefix='slvs-params-', suffix='.yaml', dir=directory)
    with os.fdopen(fd, 'w') as f:
        yaml.safe_dump({node: {'ros__parameters': params}}, f)
    return path


class NodeProcess:
    """A node in its own process, started the way `ros2 run pkg exe --ros-args ...` does.

    Parameters
    ----------
    pkg, exe : str
        Package and executable name.
    params : dict, optional
        Parameters, passed through a temporary --params-file.
    args : list of str, optional
        Extra arguments after --ros-args (e.g. ['-r', '__ns:=/test']).
    env : dict, optional
        Extra environment variables.
    """

    def __init__(self, pkg, exe, params=None, args=None, env=None, start=True):
        self.pkg, self.exe = pkg, exe
        self._params_file = write_params_file(params) if params else None
        cmd = [executable_path(pkg, exe), '--ros-args']
        if self._params_file:
            cmd += ['--params-file', self._params_file]
        cmd += list(args or [])
        self.cmd = cmd
        self.env = dict(os.environ, PYTHONUNBUFFERED='1', **(env or {}))
        self._log = tempfile.NamedTemporaryFile(prefix=f'slvs-{exe}-', suffix='.log',
                                                delete=False)
        self.proc = None
        if start:
            self.start()

    def start(self):
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=self.env, start_new_session=True)
        return self

    @property
    def pid(self):
        return self.proc.pid

    def alive(self):
        return self.proc is not None and self.proc.poll() is None

    def output(self):
        """Everything the process printed so far."""
        with open(self._log.name, errors='replace') as f:
            return f.read()

    def kill(self):
        """SIGKILL: the node dies without cleanup (for fault-injection tests)."""
        if self.alive():
            self.proc.kill()
            self.proc.wait(10)

    def stacks(self, wait=3.0):
        """Ask a live node to print every thread's stack by SIGUSR1 (run_node); all output."""
        if self.alive():
            n = len(self.output())
            self.proc.send_signal(signal.SIGUSR1)
            try:
                wait_until(lambda: 'File ' in self.output()[n:] or not self.alive(), wait,
                           what='a stack dump')
            except WaitTimeout:
                pass              # no dump (not a run_node process): the output as it is
        return self.output()

    def stop(self, timeout=25.0):
        """Ctrl-C (SIGINT) the node; returns its exit code (SIGKILL after `timeout`).

        The default outlasts run_node's bounded teardown (executor, signal thread, then
        the 15 s backstop), so a hung teardown ends with the node's stacks, not -9.
        """
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode

    def close(self):
        code = self.stop()
        if self._params_file and os.path.exists(self._params_file):
            os.unlink(self._params_file)
        self._log.close()        # the child has its own descriptor; output() reads by name
        return code

    def __del__(self):
        # a test that failed before close(): no ResourceWarning later, in another test
        log = getattr(self, '_log', None)
        if log is not None:
            log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RosPeer(GraphPeer):
    """A private rclpy Context with one node spun in a background thread, for tests.

    Use `peer.node` to create publishers, clients and subscriptions from a test without
    touching the global context. Close with `close()` (or use as a context manager).
    The spinning and shutdown are `slvs_bringup.rosutil.GraphPeer`'s; this adds bounded
    waits that raise `WaitTimeout`.
    """

    def __init__(self, name='slvs_test_peer', namespace='slvs', threads=2):
        super().__init__(name, namespace, threads)

    def wait_for_subscribers(self, publisher, count=1, timeout=10.0):
        """Wait until `publisher` has `count` matched subscriptions that have matched it too.

        The publisher's count says that this side discovered the subscriptions; each
        subscribing node may discover the publisher later, and a volatile subscription
        loses what is sent before. So every subscribing node that offers parameter services
        is then synchronised with (`sync_with`).
        """
        wait_until(lambda: publisher.get_subscription_count() >= count, timeout,
                   what=f'{count} subscriber(s) on {publisher.topic_name}')
        self._sync_endpoints(
            lambda: self.node.get_subscriptions_info_by_topic(publisher.topic_name), timeout)
        return True

    def sync_with(self, node_name, node_namespace='/slvs', timeout=10.0):
        """Return once node `node_namespace/node_name` has discovered this peer's endpoints.

        Discovery is per side and this side cannot see the other's: the node answering a
        call of its `get_parameters` service from a client made now proves it (its request
        reader matched the client's request writer and its response writer the client's
        response reader, which this participant announced after every publisher and
        subscription it has, on its reliable, ordered discovery streams). A node built
        without parameter services (another test peer) is not waited for: returns False
        once the graph lists its `get_type_description` service, which rclpy creates after
        the parameter services, without `get_parameters`. Raises WaitTimeout.
        """
        from rcl_interfaces.srv import GetParameters
        fqn = node_namespace.rstrip('/') + '/' + node_name
        service = fqn + '/get_parameters'
        client = self.node.create_client(GetParameters, service)
        try:
            deadline = time.monotonic() + timeout
            while True:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise WaitTimeout(f'{fqn} did not answer {service} within {timeout} s')
                if not client.wait_for_service(timeout_sec=min(left, 1.0)):
                    offered = self._services_of(node_name, node_namespace)
                    if fqn + '/get_type_description' in offered and service not in offered:
                        return False          # no parameter services: nothing to sync on
                    continue
                if self._request(client, GetParameters.Request(), min(left, 1.0)) is not None:
                    return True
        finally:
            self.node.destroy_client(client)

    def _services_of(self, node_name, node_namespace):
        """The service names the graph lists for a node (empty when it is not in it)."""
        try:
            names = self.node.get_service_names_and_types_by_node(node_name, node_namespace)
        except Exception:  # noqa: B902 - rclpy's NodeNameNonExistentError: not in the graph
            return set()
        return {name for name, _ in names}

    def _request(self, client, request, timeout):
        """Call once: the response, or None after `timeout` s (the request withdrawn)."""
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if done.wait(timeout):
            return future.result()
        client.remove_pending_request(future)
        return None

    def wait_for_publishers(self, topic, count=1, timeout=10.0):
        """Wait until `topic` has `count` publishers whose nodes know this peer too.

        Each publishing node is synchronised with (`sync_with`): a node's publisher sends
        nothing to a subscription it has not discovered.
        """
        wait_until(lambda: self.node.count_publishers(topic) >= count, timeout,
                   what=f'{count} publisher(s) on {topic}')
        self._sync_endpoints(lambda: self.node.get_publishers_info_by_topic(topic), timeout)
        return True

    def _sync_endpoints(self, infos, timeout):
        """Sync with the node of every endpoint `infos()` lists (not this peer's own).

        An endpoint discovered through DDS before its participant's node list arrived is
        listed under _NODE_NAME_UNKNOWN_; the list is read again until every name is known,
        for at most UNKNOWN_NAME_WAIT s; an endpoint still unnamed then is left out (there
        is no node to synchronise with by name).
        """
        deadline = time.monotonic() + timeout
        names_by = time.monotonic() + min(timeout, UNKNOWN_NAME_WAIT)
        me = (self.node.get_name(), self.node.get_namespace())
        while True:
            nodes = {(i.node_name, i.node_namespace) for i in infos()} - {me}
            unknown = {n for n in nodes if n[0] == UNKNOWN_NODE_NAME}
            if not unknown or time.monotonic() >= names_by:
                break
            time.sleep(0.02)    # a bounded poll: the graph has no event for a name change
        if unknown:
            print(f'RosPeer {self.node.get_name()}: {len(unknown)} endpoint(s) still without '
                  f'a node name after {UNKNOWN_NAME_WAIT:g} s, not synchronised with',
                  file=sys.stderr, flush=True)
        for node in nodes - unknown:
            self.sync_with(*node, timeout=max(0.5, deadline - time.monotonic()))

    @staticmethod
    def publish_until(publisher, msg, done, timeout=10.0, interval=0.05, what=None):
        """Publish `msg` every `interval` s until `done()` is truthy (returned), bounded.

        A publisher that counts a matched subscription does not mean that the subscription
        has matched the publisher: a volatile subscription loses what is sent before
        (discovery is per side). For a message whose repetition changes nothing (a pose, a
        refused command) sending it again until its effect shows is the event to wait for.
        """
        def sent_and_done():
            publisher.publish(msg)
            return done()
        return wait_until(sent_and_done, timeout, interval=interval,
                          what=what or f'the effect of a message on {publisher.topic_name}')

    def call(self, client, request, timeout=10.0):
        """Call a service and wait for the response (raises WaitTimeout)."""
        if not client.wait_for_service(timeout_sec=timeout):
            raise WaitTimeout(f'service {client.srv_name} not available after {timeout} s')
        response = self._request(client, request, timeout)
        if response is None:
            raise WaitTimeout(f'no response from {client.srv_name} within {timeout} s')
        return response

    def wait_future(self, future, timeout=10.0, what='future'):
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if not done.wait(timeout):
            raise WaitTimeout(f'timed out after {timeout} s waiting for {what}')
        return future.result()


class TopicProbe:
    """Collect messages of one topic in the background (private Context and thread).

    Parameters
    ----------
    msg_type : type
        The message class.
    topic : str
        Topic name (relative names resolve in `namespace`).
    qos : rclpy.qos.QoSProfile or int, optional
        Subscription QoS (default: reliable, keep last 100).
    peer : RosPeer, optional
        Share an existing peer's node instead of creating one.
    """

    def __init__(self, msg_type, topic, qos=100, namespace='slvs', peer=None, raw=False):
        self._own_peer = peer is None
        self.peer = RosPeer('slvs_test_probe', namespace) if peer is None else peer
        self.messages = []
        self.stamps = []
        self._cond = threading.Condition()
        self.sub = self.peer.node.create_subscription(msg_type, topic, self._on_msg, qos,
                                                      raw=raw)
        self.topic = self.sub.topic_name

    def _on_msg(self, msg):
        with self._cond:
            self.messages.append(msg)
            self.stamps.append(time.monotonic())
            self._cond.notify_all()

    def wait_for(self, predicate=None, timeout=10.0, start=0, what=None):
        """The first message (from index `start`) satisfying `predicate` (default: any)."""
        predicate = predicate or (lambda m: True)
        deadline = time.monotonic() + timeout
        i = start
        with self._cond:
            while True:
                while i < len(self.messages):
                    if predicate(self.messages[i]):
                        return self.messages[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    raise WaitTimeout(f'timed out after {timeout} s waiting for '
                                      f'{what or "a matching message"} on {self.topic} '
                                      f'({len(self.messages)} received)')
                self._cond.wait(left)

    def wait_count(self, n, timeout=10.0):
        """Wait until at least `n` messages arrived; returns them."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.messages) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise WaitTimeout(f'timed out after {timeout} s waiting for {n} messages '
                                      f'on {self.topic} ({len(self.messages)} received)')
                self._cond.wait(left)
            return list(self.messages)

    def clear(self):
        with self._cond:
            self.messages.clear()
            self.stamps.clear()

    def close(self):
        if self._own_peer:
            self.peer.close()
        else:
            self.peer.node.destroy_subscription(self.sub)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def python_node_command(module, *ros_args):
    """Command line running a node module with this interpreter (python -m module ...)."""
    return [sys.executable, '-m', module, '--ros-args', *ros_args]
