"""Configuration: find ``config/*.yaml`` and turn its sections into typed dataclasses.

The same files are read by the CLI, the trainer and the nodes. A wrong value is reported with
the file and the dotted key that holds it, never as a bare ``TypeError`` deep inside training.

Where the config folder is, in order:
1. ``$MAGCLA_CONFIG_DIR``, if set;
2. ``config/`` of the source tree this module lives in (a checkout or an editable install);
3. ``share/magcla_ros/config`` under each prefix of ``$AMENT_PREFIX_PATH`` and ``sys.prefix``
   (a colcon or pip install).
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
import types
import typing
from typing import Any, Mapping, TypeVar

import yaml

PACKAGE_NAME = 'magcla_ros'
T = TypeVar('T')


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the file and key."""


def config_dir() -> pathlib.Path:
    """Return the folder that holds the package's ``*.yaml`` configuration."""
    override = os.environ.get('MAGCLA_CONFIG_DIR')
    if override:
        path = pathlib.Path(override)
        if not path.is_dir():
            raise ConfigError(f'MAGCLA_CONFIG_DIR={override} is not a folder')
        return path
    # This file is magcla_ros/core/files/config.py: parents[3] is a checkout's root.
    source_tree = pathlib.Path(__file__).resolve().parents[3] / 'config'
    if (source_tree / 'hand.yaml').is_file():
        return source_tree
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for prefix in [*prefixes, sys.prefix]:
        candidate = pathlib.Path(prefix) / 'share' / PACKAGE_NAME / 'config'
        if (candidate / 'hand.yaml').is_file():
            return candidate
    raise ConfigError(
        'cannot find the magcla_ros config folder: set MAGCLA_CONFIG_DIR, or install the '
        'package (its config lands in share/magcla_ros/config)')


def load_yaml(name: str, directory: pathlib.Path | None = None) -> dict[str, Any]:
    """Load ``<config_dir>/<name>`` (``name`` may also be a path) as a mapping."""
    path = pathlib.Path(name)
    if not path.is_absolute() and not path.exists():
        path = (directory or config_dir()) / name
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f'cannot read config file {path}: {error}') from error
    try:
        data = yaml.safe_load(text)  # safe_load: a config file never constructs objects
    except yaml.YAMLError as error:
        raise ConfigError(f'{path}: invalid YAML: {error}') from error
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f'{path}: expected a mapping at the top level, got {type(data).__name__}')
    return data


def _check_value(value: Any, annotation: Any, key: str) -> Any:
    """Check ``value`` against a (simple) type annotation and return it, converted if safe."""
    origin = typing.get_origin(annotation)
    if annotation is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _check_value(value, option, key)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if errors else f'{key}: invalid value {value!r}')
    if origin is typing.Literal:
        allowed = typing.get_args(annotation)
        if value not in allowed:
            raise ConfigError(f'{key}: {value!r} is not one of {list(allowed)}')
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{key}: expected a list, got {value!r}')
        args = typing.get_args(annotation)
        item_type = args[0] if args else Any
        items = [_check_value(v, item_type, f'{key}[{i}]') for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f'{key}: expected a mapping, got {value!r}')
        key_type, value_type = typing.get_args(annotation) or (Any, Any)
        return {
            _check_value(k, key_type, key): _check_value(v, value_type, f'{key}.{k}')
            for k, v in value.items()
        }
    if dataclasses.is_dataclass(annotation):
        return from_mapping(annotation, value, key)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f'{key}: expected true or false, got {value!r}')
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f'{key}: expected an integer, got {value!r}')
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{key}: expected a number, got {value!r}')
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f'{key}: expected a string, got {value!r}')
        return value
    return value


def from_mapping(cls: type[T], mapping: Mapping[str, Any] | None, where: str) -> T:
    """Build dataclass ``cls`` from ``mapping``; unknown keys and bad types name their key.

    ``where`` is the dotted prefix used in error messages (for example ``train.yaml:train``).
    Missing keys keep the dataclass default.
    """
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, Mapping):
        raise ConfigError(f'{where}: expected a mapping, got {mapping!r}')
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(
            f'{where}: unknown key(s) {unknown}; known keys are {sorted(fields)}')
    values = {
        name: _check_value(value, hints[name], f'{where}.{name}')
        for name, value in mapping.items()
    }
    try:
        instance = cls(**values)
    except (TypeError, ValueError) as error:
        raise ConfigError(f'{where}: {error}') from error
    validate = getattr(instance, 'validate', None)
    if callable(validate):
        try:
            validate()
        except ValueError as error:
            raise ConfigError(f'{where}.{error}') from error
    return instance
