"""ROS graph utilities without ros2cli: message types by name, message -> YAML, QoS matching.

Imports rclpy lazily where needed; the conversions work on any rosidl-generated message.
"""

import importlib
import math

import numpy as np


def message_type(name):
    """The message class for 'pkg/msg/Type' (or 'pkg/Type'); ValueError if unknown."""
    parts = name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'message type {name!r} is not of the form pkg/msg/Type')
    pkg, kind, cls = parts
    try:
        module = importlib.import_module(f'{pkg}.{kind}')
        if not hasattr(module, cls) and '_' in cls:
            # srv / action parts: Capture_Request -> Capture.Request, ServoTo_Goal ->
            # ServoTo.Goal, ServoTo_FeedbackMessage -> ServoTo.Impl.FeedbackMessage (the
            # type of the action's feedback topic)
            outer, part = cls.split('_', 1)
            outer = getattr(module, outer)
            return getattr(outer, part) if hasattr(outer, part) else getattr(outer.Impl, part)
        return getattr(module, cls)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'unknown message type {name!r}: {exc}') from exc


def message_type_name(msg_or_cls):
    """'pkg/msg/Type' for a message instance or class."""
    cls = msg_or_cls if isinstance(msg_or_cls, type) else type(msg_or_cls)
    pkg, kind = cls.__module__.split('.')[:2]
    return f'{pkg}/{kind}/{cls.__name__}'


def message_to_plain(msg, max_array=32):
    """A message as nested dicts/lists of Python scalars (arrays longer than max_array cut).

    Long arrays (image data) are summarised as '<N values: first ...>' so a terminal echo
    stays readable; `max_array=None` keeps everything.
    """
    if hasattr(msg, 'get_fields_and_field_types'):
        return {f: message_to_plain(getattr(msg, f), max_array)
                for f in msg.get_fields_and_field_types()}
    if isinstance(msg, (bytes, bytearray, memoryview)):
        msg = list(bytes(msg))
    if isinstance(msg, np.ndarray) or (hasattr(msg, 'typecode') and hasattr(msg, 'tolist')):
        msg = msg.tolist()
    if isinstance(msg, (list, tuple)):
        if max_array is not None and len(msg) > max_array:
            head = [message_to_plain(v, max_array) for v in msg[:8]]
            return f'<{len(msg)} values: {head} ...>'
        return [message_to_plain(v, max_array) for v in msg]
    if isinstance(msg, np.generic):
        return msg.item()
    if isinstance(msg, float) and not math.isfinite(msg):
        return str(msg)
    return msg


def message_to_yaml(msg, max_array=32):
    """The message as a YAML document (like `ros2 topic echo`)."""
    import yaml
    return yaml.safe_dump(message_to_plain(msg, max_array), sort_keys=False,
                          default_flow_style=False, width=99)


def qos_for_topic(node, topic, depth=10):
    """A subscription QoS compatible with every current publisher of `topic`.

    Best effort if any publisher is best effort, transient local only if all are (as
    ros2cli does), keep last `depth`.
    """
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    infos = node.get_publishers_info_by_topic(topic)
    qos = QoSProfile(depth=depth)
    if infos:
        if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos):
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        if all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return qos


def example_message(cls, seed=1):
    """A message of type `cls` with every field set to a distinctive, deterministic value.

    Used to check that each interface crosses processes intact: two processes that call
    this with the same seed build equal messages.
    """
    msg = cls()
    for i, (name, ftype) in enumerate(cls.get_fields_and_field_types().items()):
        v = seed + i
        cur = getattr(msg, name)
        base = ftype.split('[')[0].split('<')[0]
        if hasattr(cur, 'get_fields_and_field_types'):
            setattr(msg, name, example_message(type(cur), v))
        elif ftype.startswith('sequence<') or ftype.endswith(']'):
            n = 3
            if ftype.endswith(']') and not ftype.endswith('[]'):
                n = int(ftype[ftype.rindex('[') + 1:-1])
            inner = ftype[len('sequence<'):-1] if ftype.startswith('sequence<') else base
            if '/' in inner:
                pkg, typ = inner.split('/')[0], inner.split('/')[-1]
                sub = getattr(importlib.import_module(f'{pkg}.msg'), typ)
                setattr(msg, name, [example_message(sub, v + k) for k in range(n)])
            else:
                setattr(msg, name, [_example_scalar(inner, v + k) for k in range(n)])
        else:
            setattr(msg, name, _example_scalar(base, v))
    return msg


def _example_scalar(ftype, v):
    if ftype == 'boolean':
        return v % 2 == 1
    if ftype in ('float', 'double'):
        return v + 0.25
    if ftype == 'string':
        return f'text {v}'
    if ftype in ('octet', 'char'):
        return bytes([v % 256]) if ftype == 'octet' else v % 128
    if 'int' in ftype:
        return v % 100
    raise ValueError(f'no example value for field type {ftype!r}')


def interface_types(package):
    """All message types of a package, with srv requests/responses and action parts."""
    import os

    from ament_index_python.packages import get_package_share_directory
    share = get_package_share_directory(package)
    out = []
    for kind, parts in (('msg', ('',)), ('srv', ('_Request', '_Response')),
                        ('action', ('_Goal', '_Result', '_Feedback'))):
        folder = os.path.join(share, kind)
        if not os.path.isdir(folder):
            continue
        module = importlib.import_module(f'{package}.{kind}')
        for f in sorted(os.listdir(folder)):
            if f.endswith('.' + kind):
                base = f[:-len(kind) - 1]
                for part in parts:
                    if kind == 'msg':
                        out.append(getattr(module, base))
                    else:
                        out.append(getattr(getattr(module, base), part.lstrip('_')))
    return out
