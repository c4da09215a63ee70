"""States without pickle: nested states as safetensors + JSON, written atomically.

Every file is written through :func:`magcla_ros.core.files.atomic_files.atomic_write_bytes`
(temporary file, fsync, ``os.replace``), so a reader or a resumed run sees the old file or the
whole new one, never half of it.

Nested states (a learner's ``state_dict`` with optimizer states, RNG states, counters) are
split by :func:`flatten_state` into a flat ``name -> tensor`` mapping, stored with safetensors,
and a JSON skeleton that holds every non-tensor leaf and says where each tensor goes back.
Loading parses JSON and raw tensor bytes only; nothing is ever unpickled.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Mapping

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes

from magcla_ros.core.files.atomic_files import atomic_write_bytes

METADATA_KEY = 'magcla_json'
"""The safetensors metadata entry that holds a file's JSON metadata."""

_TENSOR = '__tensor__'
_NDARRAY = '__ndarray__'
_TUPLE = '__tuple__'
_ITEMS = '__items__'


class CheckpointError(ValueError):
    """A checkpoint or state file is missing, truncated or not what it claims to be."""


def _as_storable(tensor: torch.Tensor | np.ndarray) -> torch.Tensor:
    # safetensors refuses views that share memory and non-contiguous tensors; a private,
    # contiguous CPU copy is always accepted.
    if isinstance(tensor, np.ndarray):
        tensor = torch.from_numpy(np.ascontiguousarray(tensor))
    return tensor.detach().to('cpu').contiguous().clone()


def flatten_state(state: Any, prefix: str = '') -> tuple[dict[str, torch.Tensor], Any]:
    """Split a nested state into ``(tensors, skeleton)``.

    ``state`` may nest dicts (any hashable JSON-scalar keys), lists, tuples, torch tensors,
    numpy arrays and JSON scalars. The skeleton is JSON-able: tensors and arrays are replaced
    by references into ``tensors``, tuples and dicts with non-string keys are tagged so that
    :func:`unflatten_state` rebuilds the same types (optimizer states use int keys).
    """
    tensors: dict[str, torch.Tensor] = {}

    def store(path: str, tensor: torch.Tensor) -> str:
        # Keys holding dots could name one tensor twice ({'a.b': x} and {'a': {'b': y}}).
        name = path if path not in tensors else f'{path}#{len(tensors)}'
        tensors[name] = _as_storable(tensor)
        return name

    def visit(node: Any, path: str) -> Any:
        if isinstance(node, torch.Tensor):
            return {_TENSOR: store(path, node)}
        if isinstance(node, np.ndarray):
            return {_NDARRAY: store(path, torch.from_numpy(np.ascontiguousarray(node)))}
        if isinstance(node, np.generic):
            return node.item()
        if isinstance(node, Mapping):
            if all(isinstance(k, str) and not k.startswith('__') for k in node):
                return {k: visit(v, f'{path}.{k}' if path else k) for k, v in node.items()}
            items = []
            for k, v in node.items():
                if not isinstance(k, (str, int, float, bool)) and k is not None:
                    raise TypeError(f'cannot store a key of type {type(k).__name__} at {path}')
                items.append([k, visit(v, f'{path}.{k}' if path else str(k))])
            return {_ITEMS: items}
        if isinstance(node, tuple):
            return {_TUPLE: [visit(v, f'{path}.{i}') for i, v in enumerate(node)]}
        if isinstance(node, list):
            return [visit(v, f'{path}.{i}') for i, v in enumerate(node)]
        if node is None or isinstance(node, (bool, int, float, str)):
            return node
        raise TypeError(f'cannot store a {type(node).__name__} at {path or "<root>"}')

    skeleton = visit(state, prefix)
    return tensors, skeleton


def unflatten_state(skeleton: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    """Rebuild the nested state that :func:`flatten_state` split."""

    def tensor(name: str) -> torch.Tensor:
        if name not in tensors:
            raise CheckpointError(f'state references tensor {name!r}, which the file lacks')
        return tensors[name]

    def visit(node: Any) -> Any:
        if isinstance(node, dict):
            if _TENSOR in node:
                return tensor(node[_TENSOR])
            if _NDARRAY in node:
                return tensor(node[_NDARRAY]).numpy().copy()
            if _TUPLE in node:
                return tuple(visit(v) for v in node[_TUPLE])
            if _ITEMS in node:
                return {k: visit(v) for k, v in node[_ITEMS]}
            return {k: visit(v) for k, v in node.items()}
        if isinstance(node, list):
            return [visit(v) for v in node]
        return node

    return visit(skeleton)


def save_tensors(path: str | os.PathLike[str],
                 tensors: Mapping[str, torch.Tensor | np.ndarray],
                 metadata: Any = None) -> pathlib.Path:
    """Write ``tensors`` and JSON-able ``metadata`` as one safetensors file, atomically."""
    payload = {name: _as_storable(t) for name, t in tensors.items()}
    header = {METADATA_KEY: json.dumps(metadata, sort_keys=True)}
    return atomic_write_bytes(path, save_safetensors_bytes(payload, metadata=header))


def read_safetensors_metadata(data: bytes, path: str | os.PathLike[str]) -> dict[str, str]:
    """Parse the JSON header of safetensors ``data`` (never executes anything)."""
    if len(data) < 8:
        raise CheckpointError(f'{path}: not a safetensors file (only {len(data)} bytes)')
    header_size = int.from_bytes(data[:8], 'little')
    if header_size > len(data) - 8:
        raise CheckpointError(f'{path}: not a safetensors file (header runs past the end)')
    try:
        header = json.loads(data[8:8 + header_size].decode('utf-8'))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f'{path}: not a safetensors file ({error})') from error
    if not isinstance(header, dict):
        raise CheckpointError(f'{path}: not a safetensors file (header is not a mapping)')
    metadata = header.get('__metadata__') or {}
    return metadata if isinstance(metadata, dict) else {}


def load_tensors(path: str | os.PathLike[str]) -> tuple[dict[str, torch.Tensor], Any]:
    """Read a file written by :func:`save_tensors`: ``(tensors, metadata)``."""
    path = pathlib.Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise CheckpointError(f'cannot read {path}: {error}') from error
    return decode_tensors(data, path)


def decode_tensors(data: bytes, path: str | os.PathLike[str]) -> tuple[dict[str, torch.Tensor],
                                                                       Any]:
    """Decode the bytes of a :func:`save_tensors` file: ``(tensors, metadata)``."""
    metadata_text = read_safetensors_metadata(data, path).get(METADATA_KEY, 'null')
    try:
        tensors = load_safetensors_bytes(data)
    except (SafetensorError, ValueError, RuntimeError) as error:
        raise CheckpointError(f'{path}: invalid safetensors file: {error}') from error
    try:
        metadata = json.loads(metadata_text)
    except json.JSONDecodeError as error:
        raise CheckpointError(f'{path}: invalid metadata JSON: {error}') from error
    return dict(tensors), metadata


def load_metadata(path: str | os.PathLike[str]) -> Any:
    """Read only the JSON metadata of a file written by :func:`save_tensors` (no tensors)."""
    path = pathlib.Path(path)
    try:
        with open(path, 'rb') as stream:
            size = stream.read(8)
            header_size = int.from_bytes(size, 'little') if len(size) == 8 else 0
            data = size + stream.read(min(header_size, 100_000_000))
    except OSError as error:
        raise CheckpointError(f'cannot read {path}: {error}') from error
    metadata_text = read_safetensors_metadata(data, path).get(METADATA_KEY, 'null')
    try:
        return json.loads(metadata_text)
    except json.JSONDecodeError as error:
        raise CheckpointError(f'{path}: invalid metadata JSON: {error}') from error


def save_state(path: str | os.PathLike[str], state: Any) -> pathlib.Path:
    """Write a nested state (see :func:`flatten_state`) as one safetensors file, atomically."""
    tensors, skeleton = flatten_state(state)
    return save_tensors(path, tensors, {'skeleton': skeleton})


def load_state(path: str | os.PathLike[str]) -> Any:
    """Read a nested state written by :func:`save_state`."""
    tensors, metadata = load_tensors(path)
    if not isinstance(metadata, dict) or 'skeleton' not in metadata:
        raise CheckpointError(f'{path}: not a state file (no skeleton in its metadata)')
    return unflatten_state(metadata['skeleton'], tensors)


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """Return the JSON-able state of a numpy ``Generator`` (its bit generator's state)."""
    return json.loads(json.dumps(rng.bit_generator.state))


def set_generator_state(rng: np.random.Generator, state: Mapping[str, Any]) -> None:
    """Restore a numpy ``Generator`` to a state from :func:`generator_state`."""
    expected = type(rng.bit_generator).__name__
    if state.get('bit_generator') != expected:
        raise CheckpointError(
            f'RNG state is for {state.get("bit_generator")!r}, the generator is {expected!r}')
    rng.bit_generator.state = dict(state)
