"""slvs_phase.parameters, slvs_phase.ros.params and slvs_phase.ros.conversions."""

from dataclasses import dataclass
import math

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Twist
import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from slvs_phase.parameters import (build, check_fields, markdown_table, param, ParameterError,
                                   specs, yaml_text)
from slvs_phase.ros import conversions as C
from slvs_phase.ros.params import descriptor, NodeParameters
import yaml


@dataclass(frozen=True)
class Demo:
    """A params dataclass as the cores write them."""

    radius: float = param(0.05, 'pipe radius', 'm', lo=0.001, hi=2.0)
    mode: str = param('a', 'mode', choices=('a', 'b'))
    count: int = param(3, 'count', lo=1, hi=10, read_only=True)
    limit: int = param(None, 'limit; 0: none', lo=0, hi=100, none_value=0, kind='int')
    box: tuple = param((1.0, 2.0, 3.0), 'box', 'm', lo=0.0, length=3, name='demo.box')
    hidden: float = 7.0

    def __post_init__(self):
        check_fields(self)
        if self.mode == 'b' and self.count > 5:
            raise ValueError(f'mode b needs count <= 5, got {self.count}')


def test_specs_carry_defaults_ranges_and_ros_names():
    s = {p.name: p for p in specs(Demo)}
    assert list(s) == ['radius', 'mode', 'count', 'limit', 'demo.box']
    assert s['radius'].default == 0.05 and s['radius'].allowed() == '0.001 .. 2 m'
    assert s['mode'].allowed() == 'one of a, b'
    assert s['limit'].default == 0 and s['limit'].to_field(0) is None
    assert s['demo.box'].kind == 'float[]' and s['demo.box'].default == [1.0, 2.0, 3.0]
    assert s['count'].read_only and not s['radius'].read_only


@pytest.mark.parametrize('name, value, text', [
    ('radius', 5.0, "parameter 'radius' = 5.0: out of range (allowed: 0.001 .. 2 m)"),
    ('radius', math.nan, "parameter 'radius' = nan: expected a finite number"),
    ('mode', 'c', "parameter 'mode' = 'c': mode must be one of a, b"),
    ('count', True, "parameter 'count' = True: expected a int"),
    ('demo.box', [1.0, 2.0], "parameter 'demo.box' = [1.0, 2.0]: expected 3 values"),
    ('demo.box', [1.0, -2.0, 3.0], "parameter 'demo.box' = [1.0, -2.0, 3.0]: out of range"),
])
def test_a_refused_value_is_one_sentence_naming_it(name, value, text):
    with pytest.raises(ParameterError) as info:
        build(Demo, {name: value})
    assert str(info.value).startswith(text) and '\n' not in str(info.value)
    assert info.value.name == name


def test_build_runs_post_init_and_maps_none():
    d = build(Demo, {'mode': 'b', 'count': 4, 'limit': 0, 'demo.box': [1.0, 1.0, 1.0]})
    assert d.limit is None and d.box == (1.0, 1.0, 1.0) and d.hidden == 7.0
    with pytest.raises(ParameterError, match='mode b needs count <= 5'):
        build(Demo, {'mode': 'b', 'count': 6})
    with pytest.raises(ValueError, match='radius'):
        Demo(radius=-1.0)


def test_descriptor_has_the_ranges():
    s = {p.name: p for p in specs(Demo)}
    d = descriptor(s['radius'])
    assert d.floating_point_range[0].from_value == 0.001 and \
        d.floating_point_range[0].to_value == 2.0 and d.description == 'pipe radius [m]'
    d = descriptor(s['count'])
    assert d.integer_range[0].from_value == 1 and d.read_only
    assert descriptor(s['mode']).additional_constraints == 'one of: a, b'


def test_generated_documents_round_trip():
    text = yaml_text(specs(Demo), node='/demo')
    values = yaml.safe_load(text)['/demo']['ros__parameters']
    assert values == {p.name: p.default for p in specs(Demo)}
    table = markdown_table(specs(Demo))
    assert '| `radius` | 0.05 | m | 0.001 .. 2 |  | pipe radius |' in table


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--disable-rosout-logs'])
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _node(ctx, overrides=()):
    return rclpy.create_node('demo', context=ctx, start_parameter_services=False,
                             parameter_overrides=[Parameter(k, value=v) for k, v in overrides])


def test_node_parameters_declare_validate_and_notify(context):
    node = _node(context)
    changes = []
    try:
        p = NodeParameters(node, Demo, on_change=changes.append)
        assert p['radius'] == 0.05 and node.get_parameter('demo.box').value == [1.0, 2.0, 3.0]
        assert node.describe_parameter('radius').floating_point_range[0].to_value == 2.0
        ok = node.set_parameters([Parameter('radius', value=0.1)])[0]
        assert ok.successful and p['radius'] == 0.1 and changes == [{'radius': 0.1}]
        bad = node.set_parameters([Parameter('mode', value='c')])[0]
        assert not bad.successful and "'mode'" in bad.reason and p['mode'] == 'a'
        res = node.set_parameters_atomically([Parameter('mode', value='b'),
                                              Parameter('radius', value=0.2)])
        assert res.successful and p.build(Demo).mode == 'b'
        assert not node.set_parameters([Parameter('count', value=2)])[0].successful  # r/o
    finally:
        node.destroy_node()


@pytest.mark.parametrize('overrides, text', [
    ([('radius', 5.0)], "parameter 'radius' = 5.0: out of range (allowed: 0.001 .. 2 m)"),
    ([('radius', 1)], "parameter 'radius' = 1: expected a float"),
    ([('mode', 'c')], "parameter 'mode' = 'c': mode must be one of a, b"),
    ([('count', 7), ('mode', 'b')], 'mode b needs count <= 5, got 7'),
])
def test_start_up_values_are_refused_with_one_sentence(context, overrides, text):
    node = _node(context, overrides)
    try:
        with pytest.raises(ParameterError) as info:
            NodeParameters(node, Demo)
        assert str(info.value).startswith(text), str(info.value)
    finally:
        node.destroy_node()


# -- conversions -------------------------------------------------------------------------------

@pytest.mark.parametrize('dtype, encoding', [(np.uint8, 'mono8'), (np.uint16, 'mono16'),
                                             (np.float32, '32FC1'), (np.float64, '64FC1')])
def test_image_round_trip(dtype, encoding):
    rng = np.random.default_rng(3)
    a = (rng.random((5, 7)) * 200).astype(dtype)
    msg = C.array_to_image(a, stamp_ns=1_500_000_000_123_456_789, frame_id='cam')
    assert msg.encoding == encoding and msg.step == 7 * a.itemsize
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_500_000_000, 123_456_789)
    b = C.image_to_array(msg)
    np.testing.assert_array_equal(a, b)
    assert not b.flags.owndata                       # a view of the message buffer


def test_image_refusals():
    msg = C.array_to_image(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match='not accepted'):
        C.image_to_array(msg, accept=('32FC1',))
    msg.data = msg.data[:-1]
    with pytest.raises(ValueError, match='truncated'):
        C.image_to_array(msg)


def test_stamps_are_validated():
    t = C.ns_to_stamp(2 * 10**9 + 5)
    assert C.stamp_to_ns(t) == 2 * 10**9 + 5
    with pytest.raises(ValueError, match='negative'):
        C.stamp_to_ns(Time(sec=-1, nanosec=0))
    with pytest.raises(ValueError, match='nanosec'):
        C.stamp_to_ns(Time(sec=1, nanosec=4294967295))
    with pytest.raises(ValueError, match='outside'):
        C.ns_to_stamp(-1)
    with pytest.raises(ValueError, match='outside'):
        C.ns_to_stamp(C.MAX_STAMP_NS + 1)


def test_pose_transform_and_twist_round_trips():
    rng = np.random.default_rng(5)
    q = rng.normal(size=4)
    T = C.vector_to_matrix([0.1, -0.2, 0.3, *q])
    np.testing.assert_allclose(C.pose_to_matrix(C.matrix_to_pose(T)), T, atol=1e-12)
    np.testing.assert_allclose(C.transform_to_matrix(C.matrix_to_transform(T)), T,
                               atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match='7 finite numbers'):
        C.vector_to_matrix([0, 0, 0, 0, 0, 0, 0])
    xi = rng.normal(size=6)
    assert isinstance(C.array_to_twist(xi), Twist)
    np.testing.assert_array_equal(C.twist_to_array(C.array_to_twist(xi)), xi)


def test_feature_messages():
    s = np.array([0.03, 0.001, 0.5, 0.5, -0.2])
    stamp = C.ns_to_stamp(123)
    from std_msgs.msg import Header
    m = C.array_to_features(s, Header(stamp=stamp, frame_id='cam'))
    np.testing.assert_array_equal(C.features_to_array(m), s)
    assert m.valid and m.axis_stamp == stamp and m.seam_stamp == stamp
    bad = C.array_to_features(s, Header(stamp=stamp), valid=False, reason='no pipe')
    assert not bad.valid and np.all(np.isnan(C.features_to_array(bad)))
    ax = C.cylinder_axis_msg(Header(), 'generatrix', True, point=(0.03, 0.0, 0.5), u=0.5,
                             w=-0.2, radius=0.051)
    np.testing.assert_array_equal(C.axis_to_array(ax), [0.03, 0.5, 0.5, -0.2])
    seam = C.seam_center_msg(Header(), True, point=(0.0, 0.001, 0.4), width=0.002)
    np.testing.assert_array_equal(C.seam_to_array(seam), [0.0, 0.001, 0.4])
    assert math.isnan(C.seam_center_msg(Header(), False, 'none').width)
