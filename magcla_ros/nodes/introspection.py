"""What ``ros2 topic`` and ``ros2 service`` do, as plain functions (for ``magcla topic|service``).

The venv has no ros2cli, so the commands the docs give for a Jazzy install (``ros2 topic echo
/faults/active``, ``ros2 service call /sim/pause std_srvs/srv/SetBool "{data: true}"``) get an
equivalent here; the logic lives in this module and the commands stay thin:

- :func:`~magcla_ros.bag.msgdefs.interface_class` (used here): ``'std_msgs/msg/String'`` (or
  ``'std_msgs/String'``) -> the class, for installed interface definitions only.
- :func:`message_to_data` / :func:`format_message`: a message as YAML, long arrays and strings
  cut as ``ros2 topic echo`` cuts them (``--truncate-length``, 128 by default).
- :func:`parse_values` / :func:`fill_message`: YAML text (``"{data: thumb}"``) into a message,
  every value checked against its field's type. Jazzy's generated setters check nothing unless
  ``ROS_PYTHON_CHECK_FIELDS`` is set, so a wrong value would otherwise fail only when it is
  serialized, or be sent wrong.
- :func:`subscription_qos`: a reader QoS that matches every publisher seen on the topic.
- :class:`RateMeter`: ``ros2 topic hz``'s statistics over a window of receive times.
"""
from __future__ import annotations

import array
import collections
import math
import re
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import yaml

from magcla_ros.bag.msgdefs import interface_class

TRUNCATE_LENGTH = 128
"""Elements of an array, or characters of a string, ``format_message`` shows (ros2cli's)."""

INTEGER_RANGES: dict[str, tuple[int, int]] = {
    'int8': (-2**7, 2**7 - 1), 'uint8': (0, 2**8 - 1),
    'int16': (-2**15, 2**15 - 1), 'uint16': (0, 2**16 - 1),
    'int32': (-2**31, 2**31 - 1), 'uint32': (0, 2**32 - 1),
    'int64': (-2**63, 2**63 - 1), 'uint64': (0, 2**64 - 1),
    'char': (0, 2**8 - 1), 'byte': (0, 2**8 - 1), 'octet': (0, 2**8 - 1),
}
"""The range of each integer type of the ROS IDL (``octet``/``byte`` values are bytes here)."""

FLOATS = ('float', 'double', 'float32', 'float64')

_SEQUENCE = re.compile(r'^sequence<(.+?)(?:, *(\d+))?>$')
_ARRAY = re.compile(r'^(.+)\[(\d+)\]$')
_BOUNDED_STRING = re.compile(r'^w?string(?:<(\d+)>)?$')


class MessageValueError(ValueError):
    """A value that does not fit the message: unknown field, wrong type, out of range."""


def message_to_data(value: Any, truncate_length: int | None = TRUNCATE_LENGTH) -> Any:
    """Turn a message (or a field value) into plain dicts, lists, numbers and strings.

    Arrays longer than ``truncate_length`` keep their first elements and end in ``'...'``;
    so do longer strings (``None``: nothing is cut).
    """
    if hasattr(value, 'get_fields_and_field_types'):
        return {name: message_to_data(getattr(value, name), truncate_length)
                for name in value.get_fields_and_field_types()}
    if isinstance(value, bytes) and len(value) == 1:
        return value[0]  # an octet field
    if isinstance(value, (bytes, bytearray, array.array, np.ndarray, list, tuple)):
        items = list(value)
        cut = truncate_length is not None and len(items) > truncate_length
        if cut:
            items = items[:truncate_length]
        data = [message_to_data(item, truncate_length) for item in items]
        return data + ['...'] if cut else data
    if isinstance(value, str):
        if truncate_length is not None and len(value) > truncate_length:
            return value[:truncate_length] + '...'
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


class _EchoDumper(yaml.SafeDumper):
    """Mappings as blocks (``data: thumb``), lists of scalars on one line (``[1.0, 2.0]``)."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    scalars = all(not isinstance(item, (dict, list)) for item in data)
    return dumper.represent_sequence('tag:yaml.org,2002:seq', data, flow_style=scalars)


_EchoDumper.add_representer(list, _represent_list)


def format_message(message: Any, truncate_length: int | None = TRUNCATE_LENGTH) -> str:
    """Write the message as YAML, ending in ``---`` as ``ros2 topic echo`` prints each one."""
    text = yaml.dump(message_to_data(message, truncate_length), Dumper=_EchoDumper,
                     sort_keys=False, default_flow_style=False, width=99, allow_unicode=True)
    return f'{text}---'


def parse_values(text: str) -> dict[str, Any]:
    """Read ``"{data: thumb}"``: YAML of a mapping (an empty text is the default message).

    ``yaml.safe_load`` builds only plain values: no tag in the text can construct an object.
    """
    try:
        values = yaml.safe_load(text) if text.strip() else {}
    except yaml.YAMLError as error:
        mark = getattr(error, 'problem_mark', None)
        where = f' at column {mark.column + 1}' if mark is not None else ''
        problem = getattr(error, 'problem', None) or 'not parsable'
        raise MessageValueError(f'the values are no YAML ({problem}{where}): {text!r}') from None
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise MessageValueError(
            f'the values must be a YAML mapping of fields, like "{{data: true}}", got {text!r}')
    return values


def fill_message(message: Any, values: Mapping[str, Any], path: str = '') -> Any:
    """Set ``message``'s fields from ``values``, each checked against its field type.

    Returns ``message``. Fields not named keep their defaults; an unknown field, a value of the
    wrong type or out of its type's range raises :class:`MessageValueError` naming the field.
    """
    if not isinstance(values, Mapping):
        raise MessageValueError(f'{path or "the message"}: expected a mapping of fields, got '
                                f'{values!r}')
    fields = message.get_fields_and_field_types()
    for name, value in values.items():
        where = f'{path}.{name}' if path else str(name)
        if name not in fields:
            raise MessageValueError(f'{where}: {type(message).__name__} has no such field '
                                    f'(fields: {", ".join(fields)})')
        setattr(message, name, _field_value(fields[name], value, where, getattr(message, name)))
    return message


def _field_value(field_type: str, value: Any, where: str, current: Any = None) -> Any:
    """Check and convert one value for a field of the IDL type ``field_type``."""
    sequence = _SEQUENCE.match(field_type)
    fixed = _ARRAY.match(field_type)
    if sequence or fixed:
        element_type = (sequence or fixed).group(1)
        size = (sequence or fixed).group(2)
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (list, tuple)):
            raise MessageValueError(f'{where}: expected a list ({field_type}), got {value!r}')
        if fixed and len(value) != int(size):
            raise MessageValueError(f'{where}: expected {size} elements ({field_type}), got '
                                    f'{len(value)}')
        if sequence and size is not None and len(value) > int(size):
            raise MessageValueError(f'{where}: at most {size} elements ({field_type}), got '
                                    f'{len(value)}')
        items = [_field_value(element_type, item, f'{where}[{index}]')
                 for index, item in enumerate(value)]
        if element_type in ('octet', 'byte'):
            return [bytes([item[0]]) for item in items] if fixed else b''.join(items)
        return items
    if field_type == 'boolean':
        if not isinstance(value, bool):
            raise MessageValueError(f'{where}: expected true or false, got {value!r}')
        return value
    if field_type in FLOATS:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MessageValueError(f'{where}: expected a number ({field_type}), got {value!r}')
        number = float(value)
        if field_type in ('float', 'float32') and math.isfinite(number) and \
                abs(number) > float(np.finfo(np.float32).max):
            raise MessageValueError(f'{where}: {value!r} does not fit a float32')
        return number
    if field_type in INTEGER_RANGES:
        low, high = INTEGER_RANGES[field_type]
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageValueError(f'{where}: expected an integer ({field_type}), got '
                                    f'{value!r}')
        if not low <= value <= high:
            raise MessageValueError(f'{where}: {value} is outside {field_type}\'s range '
                                    f'{low}..{high}')
        return bytes([value]) if field_type in ('octet', 'byte') else value
    string = _BOUNDED_STRING.match(field_type)
    if string:
        if not isinstance(value, str):
            raise MessageValueError(f'{where}: expected a string, got {value!r}')
        if string.group(1) is not None and len(value) > int(string.group(1)):
            raise MessageValueError(f'{where}: at most {string.group(1)} characters')
        return value
    # A nested message: 'pkg/Type'. Fill the one the message holds, or a new one in a list.
    nested = current if hasattr(current, 'get_fields_and_field_types') else \
        interface_class(field_type)()
    return fill_message(nested, value, where)


def subscription_qos(publishers: Iterable[Any], depth: int = 10) -> Any:
    """Choose a reader QoS that matches every publisher (rclpy ``TopicEndpointInfo``) seen.

    Reliable only if every publisher is, so a best-effort writer is heard too; transient local
    only if every publisher is, so a latched topic (``/faults/active``) gives its last value.
    With no publisher known: best effort and volatile, which match any writer.
    """
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    profiles = [info.qos_profile for info in publishers]
    reliable = bool(profiles) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    latched = bool(profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class RateMeter:
    """Receive times of a topic and ``ros2 topic hz``'s numbers over the last ``window``."""

    def __init__(self, window: int = 10000) -> None:
        if window < 2:
            raise ValueError(f'the window must hold at least 2 messages, got {window}')
        self.times: collections.deque[float] = collections.deque(maxlen=window)
        self.received = 0

    def add(self, time_s: float) -> None:
        """Note a message received at ``time_s`` (monotonic seconds)."""
        self.times.append(time_s)
        self.received += 1

    def statistics(self) -> dict[str, float] | None:
        """Rate (1 / mean interval), min, max and std dev of the intervals; None below 2."""
        if len(self.times) < 2:
            return None
        intervals = np.diff(np.asarray(self.times))
        mean = float(intervals.mean())
        return {'rate': 1.0 / mean if mean > 0 else math.inf, 'min': float(intervals.min()),
                'max': float(intervals.max()), 'std': float(intervals.std()),
                'window': len(self.times)}


def format_rate(statistics: Mapping[str, float]) -> str:
    """Two lines as ``ros2 topic hz`` prints them."""
    return (f'average rate: {statistics["rate"]:.3f}\n'
            f'\tmin: {statistics["min"]:.3f}s max: {statistics["max"]:.3f}s std dev: '
            f'{statistics["std"]:.5f}s window: {statistics["window"]}')


PARAMETER_FIELDS: dict[int, tuple[str, str]] = {
    1: ('bool_value', 'Boolean value is'), 2: ('integer_value', 'Integer value is'),
    3: ('double_value', 'Double value is'), 4: ('string_value', 'String value is'),
    5: ('byte_array_value', 'Byte values are'), 6: ('bool_array_value', 'Boolean values are'),
    7: ('integer_array_value', 'Integer values are'),
    8: ('double_array_value', 'Double values are'),
    9: ('string_array_value', 'String values are'),
}
"""``rcl_interfaces/msg/ParameterType`` -> the value's field, and what ``ros2 param get`` says."""


def parameter_text(value: Any) -> str:
    """Say an ``rcl_interfaces/msg/ParameterValue`` as ``ros2 param get`` does."""
    if value.type not in PARAMETER_FIELDS:
        return 'Parameter not set.'
    field, words = PARAMETER_FIELDS[value.type]
    return f'{words}: {message_to_data(getattr(value, field), None)}'


def topic_lines(names_and_types: Sequence[tuple[str, Sequence[str]]],
                show_types: bool) -> list[str]:
    """``ros2 topic list [-t]``'s lines, sorted by name."""
    return [f'{name} [{", ".join(types)}]' if show_types else name
            for name, types in sorted(names_and_types)]


def topic_info_lines(types: Sequence[str], publishers: Sequence[Any],
                     subscriptions: Sequence[Any], verbose: bool) -> list[str]:
    """``ros2 topic info [-v]``'s lines: the type, the counts, with ``verbose`` each endpoint.

    ``publishers`` and ``subscriptions`` are rclpy ``TopicEndpointInfo``: their ``str`` is the
    node, type hash, GID and QoS block ros2cli prints.
    """
    type_text = types[0] if len(types) == 1 else str(list(types))
    if not verbose:
        return [f'Type: {type_text}', f'Publisher count: {len(publishers)}',
                f'Subscription count: {len(subscriptions)}']
    lines = [f'Type: {type_text}', '', f'Publisher count: {len(publishers)}', '']
    for info in publishers:
        lines += [*str(info).splitlines(), '']
    lines += [f'Subscription count: {len(subscriptions)}', '']
    for info in subscriptions:
        lines += [*str(info).splitlines(), '']
    return lines


NODE_INFO_SECTIONS = ('Subscribers', 'Publishers', 'Service Servers', 'Service Clients',
                      'Action Servers', 'Action Clients')
"""The sections of ``ros2 node info``, in its order."""


def node_info_lines(path: str,
                    sections: Mapping[str, Sequence[tuple[str, Sequence[str]]]]) -> list[str]:
    """``ros2 node info``'s lines: the node, then each section's ``name: type``, sorted."""
    lines = [path]
    for section in NODE_INFO_SECTIONS:
        entries = [f'    {name}: {", ".join(types)}'
                   for name, types in sorted(sections.get(section, ()))]
        lines += [f'  {section}:', *(entries or [''])]  # ros2cli: a blank line for none
    return lines


def parameters_yaml(path: str, values: Mapping[str, Any]) -> str:
    """``ros2 param dump``'s YAML of a node's parameters (``ParameterValue`` messages).

    Dotted names nest (``qos.depth: 10`` is ``qos: {depth: 10}``), as ros2cli writes them and
    a ``--params-file`` reads them; a parameter not set is left out.
    """
    tree: dict[str, Any] = {}
    for name in sorted(values):
        value = values[name]
        if value.type not in PARAMETER_FIELDS:
            continue
        *parents, leaf = name.split('.')
        branch = tree
        for part in parents:
            branch = branch.setdefault(part, {})
        branch[leaf] = message_to_data(getattr(value, PARAMETER_FIELDS[value.type][0]), None)
    return yaml.safe_dump({path: {'ros__parameters': tree}}, default_flow_style=False,
                          sort_keys=True)
