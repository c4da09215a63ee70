"""ROS 2 message definitions for MCAP schemas, read from the installed ``.msg`` files.

rosbag2 stores each topic's schema as encoding ``ros2msg``: the type's ``.msg`` text, then for
every (transitive) dependency a separator line of 80 ``=``, ``MSG: <package>/<Type>`` and that
type's ``.msg`` text, depth first in order of appearance, each type once. This module builds the
same text from ``share/<package>/msg/<Type>.msg`` of the installed interface packages, and
reads the type hash (``RIHS01_...``) from the ``.json`` type description next to it.
"""
from __future__ import annotations

import functools
import importlib
import json
import os
import pathlib
import re
import sys
from typing import Any

SEPARATOR = '=' * 80
PRIMITIVES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string', 'wstring',
})
_FIELD_TYPE = re.compile(r'^\s*([A-Za-z][\w/]*)')
_STRING_BOUND = re.compile(r'^w?string<=\d+$')
INTERFACE_NAME = re.compile(r'^([a-z][a-z0-9_]*)/(?:(msg|srv|action)/)?([A-Z][A-Za-z0-9]*)$')
"""``pkg/msg/Type``, ``pkg/srv/Type``, ``pkg/action/Type`` or the short ``pkg/Type`` (a msg)."""
INTERFACE_KINDS = ('msg', 'srv', 'action')
SECTION_SEPARATOR = '---'
"""The line between a service's request and response (and an action's goal, result, feedback)."""


class MessageDefinitionError(LookupError):
    """A message type whose ``.msg`` file cannot be found or parsed."""


def split_type_name(type_name: str) -> tuple[str, str]:
    """Split ``'sensor_msgs/msg/JointState'`` or ``'sensor_msgs/JointState'`` in two."""
    parts = type_name.split('/')
    if len(parts) == 3 and parts[1] == 'msg':
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise MessageDefinitionError(f'not a message type name: {type_name!r}')


def share_directories() -> list[pathlib.Path]:
    """List the ``share/`` folders to search: ``$AMENT_PREFIX_PATH``, then ``sys.prefix``."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    out: list[pathlib.Path] = []
    for prefix in [*prefixes, sys.prefix]:
        share = pathlib.Path(prefix) / 'share'
        if share.is_dir() and share not in out:
            out.append(share)
    return out


@functools.lru_cache(maxsize=None)
def _interface_file(package: str, name: str, suffix: str) -> pathlib.Path:
    for share in share_directories():
        path = share / package / 'msg' / f'{name}{suffix}'
        if path.is_file():
            return path
    raise MessageDefinitionError(
        f'cannot find {package}/msg/{name}{suffix} under the share/ folders of '
        f'AMENT_PREFIX_PATH or {sys.prefix}')


def msg_text(type_name: str) -> str:
    """Return the ``.msg`` file text of one type."""
    package, name = split_type_name(type_name)
    return _interface_file(package, name, '.msg').read_text()


def dependencies(text: str, package: str) -> list[str]:
    """List the message types (``pkg/Type``) a ``.msg`` text uses, in order, once each."""
    out: list[str] = []
    for line in text.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        match = _FIELD_TYPE.match(line)
        if not match:
            continue
        field_type = match.group(1)
        # A constant ("int32 X=1") has a primitive type; arrays and bounds are stripped here.
        base = re.sub(r'\[.*$', '', line.split()[0])
        if base in PRIMITIVES or _STRING_BOUND.match(base) or field_type in PRIMITIVES:
            continue
        if '/' in base:
            dep_package, dep_name = split_type_name(base)
        elif base == 'Header':  # the ROS 1 shorthand, still accepted by rosidl
            dep_package, dep_name = 'std_msgs', 'Header'
        else:
            dep_package, dep_name = package, base
        dep = f'{dep_package}/{dep_name}'
        if dep not in out:
            out.append(dep)
    return out


@functools.lru_cache(maxsize=None)
def full_text(type_name: str) -> str:
    """Return the concatenated ``ros2msg`` schema of ``type_name``, as rosbag2 writes it."""
    package, name = split_type_name(type_name)
    root = f'{package}/{name}'
    parts = [msg_text(root)]
    seen = {root}

    def append(dep: str) -> None:
        text = msg_text(dep)
        parts.append(f'{SEPARATOR}\nMSG: {dep}\n{text}')
        for sub in dependencies(text, split_type_name(dep)[0]):
            if sub not in seen:
                seen.add(sub)
                append(sub)

    for dep in dependencies(parts[0], package):
        if dep not in seen:
            seen.add(dep)
            append(dep)
    return '\n'.join(part.rstrip('\n') for part in parts) + '\n'


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """Return the RIHS01 type hash of ``type_name`` from its ``.json`` description or ''."""
    package, name = split_type_name(type_name)
    try:
        path = _interface_file(package, name, '.json')
        description = json.loads(path.read_text())
    except (MessageDefinitionError, OSError, ValueError):
        return ''
    for entry in description.get('type_hashes', []):
        if entry.get('type_name') == f'{package}/msg/{name}':
            return str(entry.get('hash_string', ''))
    return ''


def full_type_name(type_name: str, kind: str = 'msg') -> str:
    """Return ``pkg/<kind>/Type`` as the graph names it, for ``pkg/Type`` or ``pkg/<kind>/Type``.

    :class:`MessageDefinitionError` for a name that is not one of ``kind`` (``msg``, ``srv``).
    """
    match = INTERFACE_NAME.match(type_name)
    if not match or (match.group(2) or kind) != kind:
        raise MessageDefinitionError(f'{type_name!r} is not a {kind} type name')
    return f'{match.group(1)}/{kind}/{match.group(3)}'


def interface_class(type_name: str, kind: str = 'msg') -> Any:
    """Return the class of an installed message (``kind='msg'``) or service (``'srv'``) type.

    Only a well-formed name whose definition is installed (``share/<package>/<kind>/<Type>.<kind>``
    of an interface package) is imported, and only as ``<package>.<kind>``: a type name from
    a bag or a remote participant never imports an arbitrary module. ``LookupError``
    (:class:`MessageDefinitionError`) with the reason otherwise.
    """
    match = INTERFACE_NAME.match(type_name)
    if not match or (match.group(2) or kind) != kind:
        example = 'std_msgs/msg/String' if kind == 'msg' else 'std_srvs/srv/Trigger'
        raise MessageDefinitionError(
            f'{type_name!r} is not a {kind} type name (like {example})')
    package, _, name = match.groups()
    if not any((share / package / kind / f'{name}.{kind}').is_file()
               for share in share_directories()):
        raise MessageDefinitionError(
            f'{type_name!r}: no {package}/{kind}/{name}.{kind} is installed under the share/ '
            f'folders of AMENT_PREFIX_PATH or {sys.prefix}')
    try:
        module = importlib.import_module(f'{package}.{kind}')
    except ImportError:
        raise MessageDefinitionError(
            f'{type_name!r}: the Python module {package}.{kind} is not installed') from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type) or (kind == 'msg' and not hasattr(cls, '_TYPE_SUPPORT')) or (
            kind == 'srv' and not hasattr(cls, 'Request')):
        raise MessageDefinitionError(f'{type_name!r}: {package}.{kind} has no type {name}')
    return cls


def definition_file(type_name: str) -> tuple[str, str, pathlib.Path]:
    """Return package, kind and installed file of ``pkg/msg|srv|action/Type`` (or ``pkg/Type``).

    :class:`MessageDefinitionError` for a malformed name or one with no file under share/.
    """
    match = INTERFACE_NAME.match(type_name)
    if not match:
        raise MessageDefinitionError(
            f'{type_name!r} is not an interface type name (like std_msgs/msg/String)')
    package, kind, name = match.group(1), match.group(2) or 'msg', match.group(3)
    for share in share_directories():
        path = share / package / kind / f'{name}.{kind}'
        if path.is_file():
            return package, kind, path
    raise MessageDefinitionError(
        f'{type_name!r}: no {package}/{kind}/{name}.{kind} is installed under the share/ '
        f'folders of AMENT_PREFIX_PATH or {sys.prefix}')


def without_comment(line: str) -> str:
    """Return ``line`` up to its ``#`` comment, if any; a ``#`` inside a quoted value stays."""
    quote = ''
    for index, char in enumerate(line):
        if quote:
            quote = '' if char == quote else quote
        elif char in '"\'':
            quote = char
        elif char == '#':
            return line[:index]
    return line


def nested_type(line: str, package: str) -> str | None:
    """Return ``pkg/msg/Type`` of a field line whose type is a message, else None.

    ``package`` is the definition's own: ``Pose pose`` in geometry_msgs is geometry_msgs's.
    """
    found = dependencies(without_comment(line), package)
    if not found:
        return None
    dep_package, dep_name = split_type_name(found[0])
    return f'{dep_package}/msg/{dep_name}'


def definition_lines(type_name: str, comments: bool = True, nested_comments: bool = False,
                     depth: int = 0) -> list[str]:
    """Return the definition as ``ros2 interface show`` prints it.

    Each field of a message type is followed by that type's fields, one tab deeper. Without
    ``comments`` the comment lines, the blank lines and trailing comments go;
    ``nested_comments`` is the same for the nested definitions (ros2cli: off unless
    ``--all-comments``).
    """
    package, _, path = definition_file(type_name)
    lines: list[str] = []
    for raw in path.read_text().splitlines():
        text = raw.rstrip()
        if not comments and text != SECTION_SEPARATOR:
            text = without_comment(text).strip()
            if not text:
                continue
        lines.append('\t' * depth + text if text else '')
        nested = nested_type(text, package) if text != SECTION_SEPARATOR else None
        if nested is not None:
            lines.extend(definition_lines(nested, nested_comments, nested_comments, depth + 1))
    return lines


def installed_interfaces() -> dict[str, list[str]]:
    """Return every installed ``pkg/kind/Type`` under the share/ folders, by kind, sorted."""
    found: dict[str, set[str]] = {kind: set() for kind in INTERFACE_KINDS}
    for share in share_directories():
        for kind in INTERFACE_KINDS:
            for path in share.glob(f'*/{kind}/*.{kind}'):
                name = f'{path.parent.parent.name}/{kind}/{path.stem}'
                if INTERFACE_NAME.match(name):
                    found[kind].add(name)
    return {kind: sorted(names) for kind, names in found.items()}
