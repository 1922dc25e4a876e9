"""Start scripts: parameter merging, the supervisor (processes / composed), the bringup CLI."""

import os
import signal
import subprocess

from geometry_msgs.msg import Twist
import pytest
from slvs_bringup import bringup
from slvs_bringup.supervisor import flatten_params, NodeSpec, params_for_node, Supervisor
from slvs_bringup.testing import executable_path, TopicProbe, wait_until
import yaml


def test_params_merge_order_and_flattening():
    docs = [{'/**': {'ros__parameters': {'a': 1, 'b': 1}},
             '/slvs/n': {'ros__parameters': {'b': 2, 'nested': {'x': 3}}},
             '/slvs/other': {'ros__parameters': {'a': 9}}},
            {'/slvs/n': {'ros__parameters': {'a': 5}}}]
    assert params_for_node(docs, 'n') == {'a': 5, 'b': 2, 'nested.x': 3}
    assert flatten_params({'p': {'q': {'r': 1}}, 's': [1, 2]}) == {'p.q.r': 1, 's': [1, 2]}
    with pytest.raises(ValueError, match='mapping'):
        params_for_node([['not', 'a', 'mapping']], 'n')


def test_variants_have_their_nodes_and_a_shared_free_egm_port(tmp_path):
    extra = tmp_path / 'extra.yaml'
    extra.write_text(yaml.safe_dump({'/slvs/servo_controller':
                                     {'ros__parameters': {'gain': 0.7}}}))
    specs = {s.name: s for s in bringup.node_specs('sim_egm', [str(extra)],
                                                   {'sim_camera': {'noise': 1.0}})}
    assert set(specs) == set(bringup.VARIANTS['sim_egm'])
    assert specs['servo_controller'].params['gain'] == 0.7
    assert specs['servo_controller'].params['mode'] == 'step'
    assert specs['sim_camera'].params['noise'] == 1.0
    assert specs['egm_bridge'].params['port'] == specs['sim_egm_robot'].params['bridge_port']
    assert specs['egm_bridge'].params['port'] > 0
    assert 'egm_bridge' not in {s.name for s in bringup.node_specs('sim_twist')}
    for v in bringup.VARIANTS:
        for s in bringup.node_specs(v):
            executable_path(s.package, s.executable)
    with pytest.raises(ValueError, match='unknown variant'):
        bringup.node_specs('nope')


def _specs():
    port = bringup.free_udp_port()
    return [NodeSpec('slvs_servo', 'egm_bridge', 'slvs_servo.nodes.egm_bridge:EgmBridge',
                     'egm_bridge', {'port': port}),
            NodeSpec('slvs_sim', 'sim_egm_robot', 'slvs_sim.nodes.sim_egm_robot:SimEgmRobot',
                     'sim_egm_robot', {'bridge_port': port}),
            NodeSpec('slvs_phase', 'phase_decoder', 'slvs_phase.nodes.phase_decoder:PhaseDecoder',
                     'phase_decoder', {})]


@pytest.mark.process
def test_dead_node_is_reported_and_the_robot_stopped(tmp_path):
    logs = []
    sup = Supervisor(_specs(), tmp_path / 'run', echo=False, log=logs.append)
    with TopicProbe(Twist, 'cmd_vel') as probe:
        try:
            sup.start()
            sup.wait_for_nodes(60.0)
            assert os.path.exists(tmp_path / 'run' / 'params' / 'egm_bridge.yaml')
            sup.children['phase_decoder'].proc.kill()
            assert sup.run() == 1
            assert sup.dead == ['phase_decoder']
            assert any('phase_decoder exited' in m for m in logs)
            assert any('robot stopped' in m for m in logs)
            msg = probe.wait_for(timeout=10.0)
            assert msg == Twist()
        finally:
            paths = {n: ch.log_path for n, ch in sup.children.items()}
            codes = sup.shutdown()
    stuck = {n: open(paths[n], errors='replace').read()[-6000:]
             for n in ('egm_bridge', 'sim_egm_robot') if codes[n] != 0}
    # a node that does not exit: its log holds every thread's stack (the supervisor's
    # SIGUSR1 before SIGTERM), so the failure says where it hung
    assert not stuck, (codes, [m for m in logs if 'supervisor' in m], stuck)
    assert codes['phase_decoder'] == -signal.SIGKILL


@pytest.mark.process
def test_composed_graph_starts_and_stops(tmp_path):
    servo = NodeSpec('slvs_servo', 'servo_controller',
                     'slvs_servo.nodes.servo_controller:ServoController', 'servo_controller', {})
    sup = Supervisor(_specs() + [servo], tmp_path / 'run', composed=True, echo=False)
    try:
        sup.start()
        sup.wait_for_nodes(60.0)
        assert sup.alive()
        assert sup.poll() == []
        # each node on the executor its own process has, none shared (issue 15: one
        # executor for all was slower than the separate processes)
        from rclpy.executors import SingleThreadedExecutor
        from slvs_phase.ros.executor import MultiThreadedExecutor
        executors = [n.executor for n in sup._nodes]
        assert len({id(e) for e in executors}) == len(executors)
        for n, e in zip(sup._nodes, executors):
            threads = getattr(type(n), 'executor_threads', None)
            assert type(e) is (MultiThreadedExecutor if threads else SingleThreadedExecutor)
            assert list(e.get_nodes()) == [n]
        assert any(getattr(type(n), 'executor_threads', None) for n in sup._nodes)
    finally:
        codes = sup.shutdown()
    assert codes == {'composed': 0}


@pytest.mark.process
def test_bringup_command_starts_the_graph_and_stops_on_ctrl_c(tmp_path):
    exe = executable_path('slvs_bringup', 'bringup')

    def output():
        with open(tmp_path / 'bringup.log') as f:
            return f.read()
    log = open(tmp_path / 'bringup.log', 'w+')
    proc = subprocess.Popen([exe, 'sim_egm', '--run-dir', str(tmp_path / 'run')], stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_until(lambda: 'all nodes up' in output() or proc.poll() is not None, 90.0,
                   what='the graph to come up')
        assert proc.poll() is None, output()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        log.close()
    out = output()
    for name in bringup.VARIANTS['sim_egm']:
        assert f'{name} exited with code 0' in out, out
    assert os.path.exists(tmp_path / 'run' / 'logs' / 'servo_controller.log')
