"""Declare a node's ROS parameters from its params dataclasses and validate changes.

    self.parameters = NodeParameters(self, DecoderParams, PhaseDecoderNodeParams,
                                     on_change=self._apply)
    decoder_params = self.parameters.build(DecoderParams)

Every `param` field (slvs_phase.parameters) becomes a ROS parameter with a
ParameterDescriptor: description and unit, FloatingPointRange / IntegerRange from lo /
hi, the choices in additional_constraints, read_only. A set request is validated by
checking each value against its spec and building every dataclass from the proposed
values (their `__post_init__` raising ValueError with a sentence), then the node's own
`check(values)` if given; a refusal returns SetParametersResult(successful=False,
reason=<that sentence>). At start-up a refused value raises ParameterError, which
`slvs_phase.ros.entry.run_node` prints as one line before exiting with status 2.
"""

import threading

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

from slvs_phase.parameters import build, INT64, ParameterError, specs

_TYPES = {'bool': ParameterType.PARAMETER_BOOL, 'int': ParameterType.PARAMETER_INTEGER,
          'float': ParameterType.PARAMETER_DOUBLE, 'str': ParameterType.PARAMETER_STRING,
          'bool[]': ParameterType.PARAMETER_BOOL_ARRAY,
          'int[]': ParameterType.PARAMETER_INTEGER_ARRAY,
          'float[]': ParameterType.PARAMETER_DOUBLE_ARRAY,
          'str[]': ParameterType.PARAMETER_STRING_ARRAY}


def descriptor(spec):
    """The rcl_interfaces ParameterDescriptor of a ParamSpec."""
    d = ParameterDescriptor(name=spec.name, type=_TYPES[spec.kind],
                            description=spec.describe(), read_only=spec.read_only)
    if spec.choices is not None:
        d.additional_constraints = 'one of: ' + ', '.join(str(c) for c in spec.choices)
    elif spec.length is not None:
        d.additional_constraints = spec.allowed()
    if not spec.is_array and (spec.lo is not None or spec.hi is not None):
        if spec.kind == 'float':
            lo = -1.7976931348623157e308 if spec.lo is None else float(spec.lo)
            hi = 1.7976931348623157e308 if spec.hi is None else float(spec.hi)
            d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
        elif spec.kind == 'int':
            lo = INT64[0] if spec.lo is None else int(spec.lo)
            hi = INT64[1] if spec.hi is None else int(spec.hi)
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
    return d


class NodeParameters:
    """The ROS parameters of one node, declared from parameter dataclasses.

    Parameters
    ----------
    node : rclpy.node.Node
    *classes : dataclass types
        Their `param` fields are declared, in order; names must be unique.
    check : callable, optional
        `check(values)` for constraints across classes; raises ValueError with a sentence.
    on_change : callable, optional
        `on_change(changed)` after an accepted run-time change, with {name: new value}.

    Raises
    ------
    ParameterError
        At construction, for a start-up value (params file, -p) that is refused.
    """

    def __init__(self, node, *classes, check=None, on_change=None):
        self._node = node
        self._classes = classes
        self._check = check
        self._on_change = on_change
        self._lock = threading.Lock()
        self.specs = {}
        for cls in classes:
            for spec in specs(cls):
                if spec.name in self.specs:
                    raise TypeError(f'parameter {spec.name} is declared twice')
                self.specs[spec.name] = spec
        for spec in self.specs.values():
            self._declare(spec)
        values = {n: node.get_parameter(n).value for n in self.specs}
        self._validate(values)
        self._values = values
        node.add_on_set_parameters_callback(self._on_set)

    def _declare(self, spec):
        try:
            self._node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
            override = getattr(self._node, '_parameter_overrides', {}).get(spec.name)
            if override is None:
                raise ParameterError(f"parameter '{spec.name}': {exc}", spec.name) from None
            value = override.value
            spec.check(value)             # raises with the allowed range when it applies
            raise ParameterError(
                f"parameter '{spec.name}' = {value!r}: expected a {spec.kind}"
                + (f' (allowed: {spec.allowed()})' if spec.allowed() else '')
                + (' (write it with a decimal point)' if spec.kind == 'float' else ''),
                spec.name, value) from None

    def _validate(self, values):
        for name, spec in self.specs.items():
            spec.check(values[name])
        for cls in self._classes:
            build(cls, values)
        if self._check is not None:
            try:
                self._check(values)
            except ParameterError:
                raise
            except (ValueError, TypeError) as exc:
                raise ParameterError(str(exc)) from exc

    def _on_set(self, parameters):
        with self._lock:
            proposed = dict(self._values)
            for p in parameters:
                if p.name in self.specs:
                    proposed[p.name] = p.value
            try:
                self._validate(proposed)
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            changed = {n: v for n, v in proposed.items() if v != self._values[n]}
            self._values = proposed
        if changed and self._on_change is not None:
            self._on_change(changed)
        return SetParametersResult(successful=True)

    def value(self, name):
        """The current ROS value of parameter `name`."""
        return self._values[name]

    __getitem__ = value

    @property
    def values(self):
        """A copy of {name: current ROS value}."""
        with self._lock:
            return dict(self._values)

    def build(self, cls, **extra):
        """`cls` built from the current values (`extra`: fields that are not parameters)."""
        return build(cls, self.values, **extra)
