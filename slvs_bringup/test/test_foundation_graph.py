"""Foundation checks: every interface crosses processes, the project command works.

Process-level: a publisher process (publish_examples.py), the `slvs` project command in
its own processes, each node executable started as `ros2 run` would and stopped by SIGINT.
"""

import os
import subprocess
import sys

import pytest
from slvs_bringup import graph
from slvs_bringup.testing import NodeProcess, TopicProbe, wait_until
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
TYPES = graph.interface_types('slvs_msgs')


@pytest.fixture(scope='module')
def example_publisher():
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, 'publish_examples.py')],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    yield proc
    proc.send_signal(2)
    out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out.decode(errors='replace')


def test_every_interface_type_is_listed():
    names = {t.__name__ for t in TYPES}
    assert {'FringeFrame', 'FringePattern', 'PatternRequest', 'CylinderAxis', 'SeamCenter',
            'ServoFeatures', 'ServoStatus', 'EgmStatus', 'Capture_Request',
            'TeachFeatures_Response', 'ServoTo_Goal', 'ServoTo_Result',
            'ServoTo_Feedback'} <= names


def test_example_messages_differ_by_seed():
    for t in TYPES:
        assert graph.example_message(t, 1) == graph.example_message(t, 1)
        assert graph.example_message(t, 1) != graph.example_message(t, 2), t.__name__


@pytest.mark.process
@pytest.mark.parametrize('msg_type', TYPES, ids=lambda t: t.__name__)
def test_interface_crosses_processes(example_publisher, msg_type):
    with TopicProbe(msg_type, f'/slvs_test/{msg_type.__name__}') as probe:
        msg = probe.wait_for(timeout=20.0)
    assert msg == graph.example_message(msg_type)


@pytest.mark.process
def test_echo_prints_a_slvs_message_from_another_process(example_publisher):
    out = subprocess.run([sys.executable, '-m', 'slvs_bringup.cli', 'topic', 'echo',
                          '/slvs_test/ServoFeatures', '--once', '--timeout', '20',
                          '--timeout-total'],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    doc = yaml.safe_load(out.stdout.split('\n---')[0])
    expected = graph.message_to_plain(graph.example_message(graph.message_type(
        'slvs_msgs/msg/ServoFeatures')))
    assert doc == expected


@pytest.mark.process
def test_topic_and_node_list_see_another_process(example_publisher):
    def listed():
        out = subprocess.run([sys.executable, '-m', 'slvs_bringup.cli', 'topic', 'list',
                              '-t'], capture_output=True, text=True, timeout=60)
        return '/slvs_test/ServoFeatures [slvs_msgs/msg/ServoFeatures]' in out.stdout
    wait_until(listed, 60, what='the example topics in `slvs topic list`')

    def node_listed():
        out = subprocess.run([sys.executable, '-m', 'slvs_bringup.cli', 'node', 'list'],
                             capture_output=True, text=True, timeout=60)
        return '/slvs_example_publisher' in out.stdout.split()
    wait_until(node_listed, 60, what='the publisher in `slvs node list`')


def test_unknown_type_and_package_give_clear_errors():
    with pytest.raises(ValueError, match='pkg/msg/Type'):
        graph.message_type('nonsense')
    with pytest.raises(ValueError, match='unknown message type'):
        graph.message_type('slvs_msgs/msg/NoSuchThing')
    out = subprocess.run([sys.executable, '-m', 'slvs_bringup.cli', 'run', 'no_such_pkg',
                          'x'], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "package 'no_such_pkg' not found" in out.stderr


NODES = [('slvs_phase', 'trigger_driver'), ('slvs_phase', 'phase_decoder'),
         ('slvs_phase', 'feature_extractor'), ('slvs_servo', 'servo_controller'),
         ('slvs_servo', 'egm_bridge'), ('slvs_sim', 'sim_camera'),
         ('slvs_sim', 'sim_egm_robot')]


@pytest.mark.process
@pytest.mark.parametrize('pkg,exe', NODES, ids=[n[1] for n in NODES])
def test_node_starts_spins_and_exits_cleanly_on_ctrl_c(pkg, exe):
    with TopicProbe(graph.message_type('rcl_interfaces/msg/Log'), '/rosout') as probe:
        node = NodeProcess(pkg, exe, args=['-r', f'__ns:=/foundation_{exe}'])
        try:
            wait_until(lambda: f'/foundation_{exe}' in {
                ns for _, ns in probe.peer.node.get_node_names_and_namespaces()} or
                not node.alive(), 60, what=f'node {exe} on the graph')
            assert node.alive(), node.output()
        finally:
            code = node.stop()
            node.close()
    assert code == 0, f'{exe} exited with {code}:\n{node.output()}'
