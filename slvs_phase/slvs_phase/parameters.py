"""Node parameters declared once, in the fields of the params dataclasses (pure: no rclpy).

A dataclass field written with `param(...)` is a node parameter. Its default, description,
unit, allowed range (`lo` / `hi`: minimum and maximum, or `choices`) and whether it may
change at run time (`read_only`) live in the field's metadata, in the one place the
dataclass is written:

    @dataclass(frozen=True)
    class ExtractionParams:
        radius: float = param(0.051, 'pipe outer radius', 'm', lo=0.001, hi=2.0)

        def __post_init__(self):
            check_fields(self)          # the ranges above, one sentence on refusal

Fields without `param` metadata are internal (not node parameters). `specs(cls)` lists a
class's `ParamSpec`s; `slvs_phase.ros.params` declares them as ROS parameters with
descriptors and validates a change by building the dataclass (its `__post_init__` raising
ValueError with a sentence); `markdown_table` and `yaml_text` write the README tables and
config files that the architecture tests compare with the dataclasses.

Values are in SI units unless `unit` says otherwise. On the ROS side a field whose Python
value is None is represented by `none_value` (e.g. saturation_dn 0 = the dtype maximum),
tuples by lists.
"""

import dataclasses
import math

import numpy as np

_KEY = 'slvs_param'
_NO_NONE = object()
INT64 = (-2**63, 2**63 - 1)


class ParameterError(ValueError):
    """A parameter value that is refused; the message is one sentence naming it.

    Attributes
    ----------
    name : str or None
        The parameter (None when the refusal concerns several together).
    value : object
        The refused value.
    """

    def __init__(self, message, name=None, value=None):
        super().__init__(message)
        self.name, self.value = name, value


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One node parameter, as `param` declared it (see the module docstring).

    `default` is the ROS-side value (None mapped to `none_value`, tuples to lists); `kind`
    is one of 'bool', 'int', 'float', 'str', 'bool[]', 'int[]', 'float[]', 'str[]'.
    """

    name: str
    field: str
    default: object
    kind: str
    description: str
    unit: str = ''
    lo: object = None
    hi: object = None
    choices: tuple = None
    read_only: bool = False
    length: int = None
    none_value: object = _NO_NONE

    @property
    def is_array(self):
        """True for array parameters (ranges and choices then apply to each element)."""
        return self.kind.endswith('[]')

    def allowed(self, with_unit=True):
        """The allowed values in words: '0.001 .. 2 m', 'one of a, b', '>= 0 s' or ''."""
        unit = f' {self.unit}' if self.unit and with_unit else ''
        if self.choices is not None:
            text = 'one of ' + ', '.join(str(c) for c in self.choices)
        elif self.lo is not None and self.hi is not None:
            text = f'{_fmt(self.lo)} .. {_fmt(self.hi)}{unit}'
        elif self.lo is not None:
            text = f'>= {_fmt(self.lo)}{unit}'
        elif self.hi is not None:
            text = f'<= {_fmt(self.hi)}{unit}'
        else:
            text = ''
        if self.length is not None:
            text = f'{self.length} values' + (f', each {text}' if text else '')
        return text

    def check(self, value):
        """Raise ParameterError with one sentence if the ROS value `value` is refused."""
        items = value if self.is_array else [value]
        if self.is_array and isinstance(value, (str, bytes)) or \
                self.is_array and not hasattr(value, '__len__'):
            self._refuse(value, f'expected a list of {self.kind[:-2]}')
        if self.length is not None and len(items) != self.length:
            self._refuse(value, f'expected {self.length} values')
        base = self.kind.rstrip('[]')
        for v in items:
            if not _is_kind(v, base):
                self._refuse(value, f'expected {"a list of " if self.is_array else "a "}'
                                    f'{base}')
            if base in ('int', 'float'):
                if not math.isfinite(v):
                    self._refuse(value, 'expected a finite number')
                if (self.lo is not None and v < self.lo) or \
                        (self.hi is not None and v > self.hi):
                    self._refuse(value, 'out of range')
            if self.choices is not None and v not in self.choices:
                raise ParameterError(
                    f"parameter '{self.name}' = {value!r}: {self.name} must be one of "
                    f"{', '.join(str(c) for c in self.choices)}", self.name, value)

    def _refuse(self, value, what):
        allowed = self.allowed()
        if self.is_array and not isinstance(value, (str, bytes)) and hasattr(value, '__len__'):
            value = [_plain(v) for v in value]
        raise ParameterError(f"parameter '{self.name}' = {value!r}: {what}"
                             + (f' (allowed: {allowed})' if allowed else ''), self.name, value)

    def to_field(self, value):
        """The dataclass field value of the ROS value `value`."""
        if self.none_value is not _NO_NONE and value == self.none_value:
            return None
        if self.is_array:
            return tuple(value)
        if self.kind == 'float':
            return float(value)
        return value

    def to_ros(self, value):
        """The ROS value of the dataclass field value `value`."""
        if value is None and self.none_value is not _NO_NONE:
            return self.none_value
        if self.is_array:
            return [_plain(v) for v in value]
        return _plain(value)

    def describe(self):
        """The description with its unit, as a ROS ParameterDescriptor shows it."""
        return self.description + (f' [{self.unit}]' if self.unit else '')


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    return v


def _is_kind(v, base):
    if base == 'bool':
        return isinstance(v, (bool, np.bool_))
    if isinstance(v, (bool, np.bool_)):
        return False
    if base == 'int':
        return isinstance(v, (int, np.integer))
    if base == 'float':
        return isinstance(v, (int, float, np.integer, np.floating))
    return isinstance(v, str)


def _fmt(v):
    if isinstance(v, float):
        return f'{v:.6g}'
    return str(v)


def param(default=dataclasses.MISSING, description='', unit='', *, lo=None, hi=None,
          choices=None, read_only=False, name=None, kind=None, length=None,
          none_value=_NO_NONE, default_factory=dataclasses.MISSING):
    """A dataclass field that is a node parameter (see the module docstring).

    Parameters
    ----------
    default, default_factory
        As for `dataclasses.field`.
    description : str
        One sentence, without the unit.
    unit : str
        Unit when not obvious ('m', 's', 'rad/s', 'DN', 'px', 'Hz', '1/s'); '' for none.
    lo, hi : number, optional
        Inclusive bounds, minimum and maximum (each element of an array).
    choices : sequence, optional
        The allowed values (instead of a range).
    read_only : bool
        True: set at start-up only.
    name : str, optional
        The ROS parameter name when it differs from the field name (e.g. 'timing.settle').
    kind : str, optional
        The ROS type when the default does not tell it (e.g. 'str[]' for an empty list).
    length : int, optional
        Required length of an array parameter.
    none_value : optional
        The ROS value that stands for None in the field.
    """
    meta = {_KEY: {'description': description, 'unit': unit, 'lo': lo, 'hi': hi,
                   'choices': None if choices is None else tuple(choices),
                   'read_only': read_only, 'name': name, 'kind': kind, 'length': length,
                   'none_value': none_value}}
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


def _kind_of(annotation, default):
    if isinstance(annotation, type) and annotation in (bool, int, float, str):
        return annotation.__name__
    if isinstance(annotation, str) and annotation in ('bool', 'int', 'float', 'str'):
        return annotation
    if isinstance(default, (list, tuple)):
        if not default:
            raise TypeError('give kind= for an empty list default')
        return _kind_of(None, default[0]) + '[]'
    for t in (bool, int, float, str):
        if isinstance(default, t):
            return t.__name__
    if isinstance(default, np.floating):
        return 'float'
    raise TypeError(f'no parameter kind for the default {default!r}')


def specs(cls):
    """The `ParamSpec`s of the dataclass `cls` (or of an instance), in field order."""
    out = []
    for f in dataclasses.fields(cls):
        meta = f.metadata.get(_KEY)
        if meta is None:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            raise TypeError(f'parameter field {f.name} of {cls.__name__} needs a default')
        none_value = meta['none_value']
        probe = none_value if default is None and none_value is not _NO_NONE else default
        kind = meta['kind'] or _kind_of(f.type, probe)
        spec = ParamSpec(name=meta['name'] or f.name, field=f.name, default=None,
                         kind=kind, description=meta['description'], unit=meta['unit'],
                         lo=meta['lo'], hi=meta['hi'], choices=meta['choices'],
                         read_only=meta['read_only'], length=meta['length'],
                         none_value=none_value)
        ros_default = spec.to_ros(default)
        if kind == 'float':
            ros_default = float(ros_default)
        elif kind == 'float[]':
            ros_default = [float(v) for v in ros_default]
        out.append(dataclasses.replace(spec, default=ros_default))
    return out


def check_fields(obj):
    """Check every `param` field of the dataclass instance `obj` against its spec.

    Call it first in `__post_init__`; raises ParameterError (a ValueError) with one
    sentence naming the parameter, its value and what is allowed.
    """
    for spec in specs(type(obj)):
        spec.check(spec.to_ros(getattr(obj, spec.field)))


def build(cls, values, **extra):
    """An instance of `cls` from ROS values by parameter name (missing: the defaults).

    `extra` gives fields that are not parameters. ValueError / TypeError from the
    class's `__post_init__` come out as ParameterError with the class's sentence.
    """
    kwargs = dict(extra)
    for spec in specs(cls):
        if spec.name in values:
            spec.check(values[spec.name])
            kwargs[spec.field] = spec.to_field(values[spec.name])
    try:
        return cls(**kwargs)
    except ParameterError:
        raise
    except (ValueError, TypeError) as exc:
        raise ParameterError(str(exc)) from exc


def defaults(*classes):
    """{name: ROS default} of the parameters of `classes`."""
    return {s.name: s.default for cls in classes for s in specs(cls)}


# -- documents -------------------------------------------------------------------------------

def _md_value(v):
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        text = f'{v:.6g}'
        return text if ('.' in text or 'e' in text or 'n' in text) else text + '.0'
    if isinstance(v, str):
        return f"'{v}'" if v == '' else v
    if isinstance(v, list):
        return '[' + ', '.join(_md_value(x) for x in v) + ']'
    return str(v)


def markdown_table(spec_list):
    """A Markdown table of parameters: name, default, unit, allowed, read-only, description."""
    rows = ['| parameter | default | unit | allowed | read-only | description |',
            '|---|---|---|---|---|---|']
    for s in spec_list:
        desc = s.description.replace('|', '\\|')
        rows.append(f'| `{s.name}` | {_md_value(s.default)} | {s.unit} | '
                    f'{s.allowed(with_unit=False).replace("|", chr(92) + "|")} | '
                    f'{"yes" if s.read_only else ""} | {desc} |')
    return '\n'.join(rows) + '\n'


def _yaml_scalar(v):
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        text = repr(v)
        return text if ('.' in text or 'e' in text or 'n' in text) else text + '.0'
    if isinstance(v, str):
        return "''" if v == '' else f"'{v}'"
    if isinstance(v, list):
        return '[' + ', '.join(_yaml_scalar(x) for x in v) + ']'
    return str(v)


def yaml_text(spec_list, node='/**', header=''):
    """A ROS params-file of `spec_list` at their defaults, one commented line per parameter.

    Dotted names are written flat ('timing.settle: 0.0'), which ROS reads like nesting.
    """
    lines = [f'# {line}' if line else '#' for line in header.splitlines()]
    lines += [f'{node}:', '  ros__parameters:']
    for s in spec_list:
        note = s.describe()
        allowed = s.allowed()
        if allowed:
            note += f'; {allowed}'
        if s.read_only:
            note += '; read-only'
        lines.append(f'    {s.name}: {_yaml_scalar(s.default)}  # {note}')
    return '\n'.join(lines) + '\n'
