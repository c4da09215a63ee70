"""Exported policies: one safetensors file per agent, a normalizer and a JSON manifest.

``models/<name>/`` holds::

    manifest.json            what the model is (task, algorithm, agents, layout, budget, ...)
    normalizer.safetensors   obs / goal mean and std, clip values
    <agent>.safetensors      that agent's actor: layer{k}.weight (out, in), layer{k}.bias (out,)

Loading never unpickles: the manifest is JSON, tensors are safetensors, and before any tensor
is read the loader checks that the manifest parses and has a known format version, that the
files exist, and that every tensor's shape and dtype (read from the safetensors JSON header)
fit the layout the manifest declares. ``expect`` refuses a model for the wrong task, agents or
neighbour graph with a message naming the field and both values.

An :class:`AgentPolicy` runs in numpy float32, the computation each ROS agent node runs::

    x = [clip((clip(obs, +-clip_obs) - obs_mean) / obs_std, +-norm_clip),
         clip((clip(goal, +-clip_obs) - goal_mean) / goal_std, +-norm_clip),
         prev_actions[observed_actuators],
         disabled]                                  # only for a fault_input model
    a = tanh(W_L relu(... relu(W_0 x + b_0) ...) + b_L)

A model trained with ``fault_input`` (manifest ``fault_input``: true; a manifest without the key
is a model without it) also reads the disabled mask: one float per agent of
``layout.fault_agents``, 1.0 where that agent is held open by a fault. Callers that know no
fault pass nothing (the healthy hand); a model without ``fault_input`` ignores the mask.

Rows of a batch are computed one at a time, so a row's result never depends on the batch it
came in (BLAS kernels differ between matrix-vector and matrix-matrix products) and the same
inputs always give the same bits.
"""
from __future__ import annotations

import json
import os
import pathlib
import shutil
import tempfile
from typing import Any, Mapping, Sequence

import numpy as np

from magcla_ros.core.files.atomic_files import folder_mode, fsync_directory

MANIFEST_FILE = 'manifest.json'
NORMALIZER_FILE = 'normalizer.safetensors'
FORMAT_NAME = 'magcla-policy'
FORMAT_VERSION = 1
KNOWN_FORMAT_VERSIONS = (1,)
HIDDEN_ACTIVATION = 'relu'
OUTPUT_ACTIVATION = 'tanh'
NORMALIZER_KEYS = ('obs_mean', 'obs_std', 'goal_mean', 'goal_std', 'clip_obs', 'norm_clip')
EXPECTABLE_FIELDS = ('task', 'algo', 'replay', 'agents', 'neighbours', 'actuators', 'seed',
                     'obs_dim', 'goal_dim', 'n_actuators')
"""Manifest fields ``expect`` may name."""


class PolicyError(ValueError):
    """An exported policy is missing, malformed, or not the one the caller expects."""


def agent_file(agent: str) -> str:
    """File name of ``agent``'s actor."""
    return f'{agent}.safetensors'


# ------------------------------------------------------------------------------------- export

def export_target_problem(directory: str | os.PathLike[str]) -> str | None:
    """Say why exporting a model to ``directory`` would destroy something else; None if not.

    An export replaces the folder whole, so it may only go where nothing else would be lost:
    a path that does not exist yet, an empty folder, or a model folder holding nothing but
    its own files (an earlier export). A typo such as ``--export models`` would otherwise
    delete every model beside the new one.
    """
    directory = pathlib.Path(directory)
    if not directory.exists():
        return None
    if not directory.is_dir():
        return f'{directory} is a file, not a model folder'
    entries = sorted(directory.iterdir())
    if not entries:
        return None
    try:
        manifest = read_manifest(directory)
        own = {MANIFEST_FILE, manifest.get('normalizer_file', NORMALIZER_FILE),
               *manifest['actor'].get('files', {}).values()}
    except (PolicyError, AttributeError):
        own = set()
    others = [e.name + ('/' if e.is_dir() else '') for e in entries
              if e.name not in own or not e.is_file()]
    if not others:
        return None
    shown = ', '.join(others[:3]) + (f' and {len(others) - 3} more' if len(others) > 3 else '')
    if own:
        return (f'{directory} holds a model and other things ({shown}); an export replaces '
                'the folder whole, deleting them: move them out or name another folder')
    return (f'{directory} is not empty and holds no exported model ({shown}); an export '
            'replaces the folder whole, deleting what is there: name a new folder, for example '
            f'{directory / "NAME"}')


def export_policy(learner: Any, directory: str | os.PathLike[str],
                  manifest_extra: Mapping[str, Any]) -> pathlib.Path:
    """Write ``learner``'s actors, normalizer and manifest to ``directory``, atomically.

    Everything is written into a temporary sibling folder, fsync'ed, then renamed into place
    (an existing model there is replaced), so a reader never sees half a model.

    ``manifest_extra`` adds fields: at least ``task`` and ``replay``; usually ``seed``,
    ``training`` (epochs, cycles, batches, episodes, env_steps, updates, wall_time_s) and
    ``validation_success``. Its keys override the derived ones.
    """
    import magcla_ros
    from safetensors.torch import save as save_safetensors_bytes

    directory = pathlib.Path(directory)
    problem = export_target_problem(directory)
    if problem:
        raise PolicyError(f'cannot export: {problem}')
    layout = learner.layout
    partition = layout.partition
    manifest: dict[str, Any] = {
        'format': FORMAT_NAME,
        'format_version': FORMAT_VERSION,
        'package_version': magcla_ros.__version__,
        'algo': layout.algo,
        'agents': list(layout.agents),
        'actuators': {a: list(partition.actuator_names_of(a)) for a in layout.agents},
        'neighbours': {a: list(partition.neighbours.get(a, ())) for a in layout.agents},
        'obs_dim': layout.obs_dim,
        'goal_dim': layout.goal_dim,
        'n_actuators': layout.n_actuators,
        'layout': layout.manifest(),
        'fault_input': layout.fault_input,
        'actor': {
            'hidden_sizes': list(learner.config.hidden_sizes),
            'hidden_activation': HIDDEN_ACTIVATION,
            'output_activation': OUTPUT_ACTIVATION,
            'files': {a: agent_file(a) for a in layout.agents},
        },
        'normalizer_file': NORMALIZER_FILE,
    }
    manifest.update(json.loads(json.dumps(dict(manifest_extra))))
    for required in ('task', 'replay'):
        if required not in manifest:
            raise ValueError(f'export_policy: manifest_extra must give {required!r}')

    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f'.tmp-{directory.name}.',
                                            dir=directory.parent))
    try:
        # mkdtemp makes the folder 0700; a model is for every user of the machine to load.
        # Best effort: a filesystem that refuses modes must not cost the model.
        try:
            staging.chmod(folder_mode())
        except OSError:
            pass
        files = {agent_file(a): learner.agent_actor_tensors(a) for a in layout.agents}
        files[NORMALIZER_FILE] = learner.normalizer_tensors()
        for name, tensors in files.items():
            payload = {k: v.detach().cpu().float().contiguous() for k, v in tensors.items()}
            _write_synced(staging / name, save_safetensors_bytes(payload))
        _write_synced(staging / MANIFEST_FILE,
                      (json.dumps(manifest, indent=2, sort_keys=True) + '\n').encode())
        fsync_directory(staging)
        _replace_directory(staging, directory)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    fsync_directory(directory.parent)
    return directory


def _write_synced(path: pathlib.Path, data: bytes) -> None:
    with open(path, 'wb') as stream:
        stream.write(data)
        stream.flush()
        os.fsync(stream.fileno())


def _replace_directory(staging: pathlib.Path, directory: pathlib.Path) -> None:
    """Rename ``staging`` to ``directory``; an existing model is moved aside first.

    A folder cannot be atomically replaced by another non-empty one; the old model is renamed
    away, the new one renamed in, then the old one deleted. A crash in between leaves the old
    model under ``.old-*`` and no half-written model under ``directory``.
    """
    if not directory.exists():
        os.replace(staging, directory)
        return
    retired = pathlib.Path(tempfile.mkdtemp(prefix=f'.old-{directory.name}.',
                                            dir=directory.parent))
    os.replace(directory, retired / directory.name)
    os.replace(staging, directory)
    shutil.rmtree(retired, ignore_errors=True)


# --------------------------------------------------------------------------------- checking

_SAFETENSORS_DTYPES = {'F32': np.float32}


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Parse and check ``directory/manifest.json`` (format, version, required fields)."""
    directory = pathlib.Path(directory)
    path = directory / MANIFEST_FILE
    if not directory.is_dir():
        raise PolicyError(f'{directory}: no such model folder')
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise PolicyError(f'{directory}: missing {MANIFEST_FILE}') from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise PolicyError(f'{path}: cannot parse the manifest: {error}') from None
    if not isinstance(manifest, dict):
        raise PolicyError(f'{path}: the manifest is not a JSON object')
    if manifest.get('format') != FORMAT_NAME:
        raise PolicyError(f'{path}: format is {manifest.get("format")!r}, '
                          f'expected {FORMAT_NAME!r}')
    version = manifest.get('format_version')
    if version not in KNOWN_FORMAT_VERSIONS:
        raise PolicyError(f'{path}: format_version {version!r} is not one this package reads '
                          f'({", ".join(map(str, KNOWN_FORMAT_VERSIONS))})')
    for key, kind in (('task', str), ('algo', str), ('replay', str), ('agents', list),
                      ('actuators', dict), ('neighbours', dict), ('layout', dict),
                      ('actor', dict), ('obs_dim', int), ('goal_dim', int),
                      ('n_actuators', int)):
        if not isinstance(manifest.get(key), kind):
            article = 'an' if kind.__name__[0] in 'aeiou' else 'a'
            raise PolicyError(f'{path}: field {key!r} is missing or not {article} '
                              f'{kind.__name__}')
    agents = manifest['agents']
    layout_agents = manifest['layout'].get('agents')
    if not isinstance(layout_agents, dict) or sorted(layout_agents) != sorted(agents):
        raise PolicyError(f'{path}: layout.agents does not list the agents {agents}')
    for agent in agents:
        entry = layout_agents[agent]
        for key in ('actuators', 'observed_actuators'):
            values = entry.get(key)
            if not isinstance(values, list) or any(
                    not isinstance(v, int) or not 0 <= v < manifest['n_actuators']
                    for v in values):
                raise PolicyError(f'{path}: layout.agents.{agent}.{key} is not a list of '
                                  f'action indices below {manifest["n_actuators"]}')
    fault_input = manifest.get('fault_input', False)
    if not isinstance(fault_input, bool):
        raise PolicyError(f'{path}: field \'fault_input\' is not true or false')
    fault_agents = manifest['layout'].get('fault_agents')
    if fault_input and (not isinstance(fault_agents, list) or not fault_agents
                        or not all(isinstance(a, str) for a in fault_agents)
                        or len(set(fault_agents)) != len(fault_agents)):
        raise PolicyError(f'{path}: a fault_input model needs layout.fault_agents, the '
                          'agents of its disabled mask (a list of distinct names)')
    hidden = manifest['actor'].get('hidden_sizes')
    if not isinstance(hidden, list) or not all(isinstance(h, int) and h > 0 for h in hidden):
        raise PolicyError(f'{path}: actor.hidden_sizes is not a list of positive widths')
    if (manifest['actor'].get('hidden_activation') != HIDDEN_ACTIVATION
            or manifest['actor'].get('output_activation') != OUTPUT_ACTIVATION):
        raise PolicyError(f'{path}: actor activations must be {HIDDEN_ACTIVATION} / '
                          f'{OUTPUT_ACTIVATION}')
    return manifest


def _canonical(value: Any) -> Any:
    """JSON view of a value (tuples -> lists, numpy -> Python) for comparisons."""
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def check_expectations(manifest: Mapping[str, Any], expect: Mapping[str, Any] | None,
                       where: str) -> None:
    """Refuse ``manifest`` if a field in ``expect`` differs; the message names both values."""
    for key, wanted in (expect or {}).items():
        if key not in EXPECTABLE_FIELDS:
            raise PolicyError(f'cannot expect {key!r}; expectable fields: '
                              f'{", ".join(EXPECTABLE_FIELDS)}')
        actual, wanted = _canonical(manifest.get(key)), _canonical(wanted)
        if key == 'agents' and isinstance(wanted, list) and isinstance(actual, list):
            # The stacking order is the model's business; the set of agents is the contract.
            same = sorted(actual) == sorted(wanted)
        elif key == 'neighbours' and isinstance(wanted, dict) and isinstance(actual, dict):
            same = ({k: sorted(v) for k, v in actual.items()}
                    == {k: sorted(v) for k, v in wanted.items()})
        else:
            same = actual == wanted
        if not same:
            raise PolicyError(f'{where}: model {key} is {actual!r}, expected {wanted!r}')


def safetensors_header(path: pathlib.Path) -> dict[str, Any]:
    """Tensor names -> ``{'dtype', 'shape'}`` from a safetensors file's JSON header.

    Reads only the 8-byte length and the JSON header: a file that is not safetensors (a
    pickle, say) is refused without executing or loading anything.
    """
    try:
        with open(path, 'rb') as stream:
            size_bytes = stream.read(8)
            total = os.fstat(stream.fileno()).st_size
            if len(size_bytes) < 8:
                raise PolicyError(f'{path}: not a safetensors file (too short)')
            header_size = int.from_bytes(size_bytes, 'little')
            if header_size <= 0 or header_size > min(total - 8, 100_000_000):
                raise PolicyError(f'{path}: not a safetensors file (bad header length)')
            header = json.loads(stream.read(header_size).decode('utf-8'))
    except FileNotFoundError:
        raise PolicyError(f'missing file {path}') from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise PolicyError(f'{path}: not a safetensors file ({error})') from None
    except OSError as error:
        raise PolicyError(f'cannot read {path}: {error}') from None
    if not isinstance(header, dict):
        raise PolicyError(f'{path}: not a safetensors file (header is not an object)')
    tensors = {}
    data_size = total - 8 - header_size
    for name, info in header.items():
        if name == '__metadata__':
            continue
        if not isinstance(info, dict) or not isinstance(info.get('shape'), list) \
                or not isinstance(info.get('data_offsets'), list):
            raise PolicyError(f'{path}: malformed header entry {name!r}')
        begin, end = info['data_offsets']
        if not 0 <= begin <= end <= data_size:
            raise PolicyError(f'{path}: tensor {name!r} lies outside the file')
        tensors[name] = {'dtype': info.get('dtype'), 'shape': tuple(info['shape'])}
    return tensors


def _check_tensors(path: pathlib.Path, expected: Mapping[str, tuple[int, ...]]) -> None:
    header = safetensors_header(path)
    if sorted(header) != sorted(expected):
        raise PolicyError(f'{path}: holds tensors {sorted(header)}, expected {sorted(expected)}')
    for name, shape in expected.items():
        info = header[name]
        if info['dtype'] not in _SAFETENSORS_DTYPES:
            raise PolicyError(f'{path}: tensor {name!r} has dtype {info["dtype"]}, expected F32')
        if info['shape'] != tuple(shape):
            raise PolicyError(f'{path}: tensor {name!r} has shape {list(info["shape"])}, '
                              f'the manifest\'s layout needs {list(shape)}')


def _load_arrays(path: pathlib.Path) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    try:
        arrays = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise PolicyError(f'{path}: cannot load tensors: {error}') from None
    out = {}
    for name, array in arrays.items():
        array = np.array(array, dtype=np.float32, order='C')  # keeps 0-d clip values 0-d
        array.setflags(write=False)
        out[name] = array
    return out


def mask_agents(manifest: Mapping[str, Any]) -> tuple[str, ...]:
    """Return the agents of the disabled mask a model's actors read (none without it)."""
    if not manifest.get('fault_input', False):
        return ()
    return tuple(manifest['layout']['fault_agents'])


def actor_tensor_shapes(manifest: Mapping[str, Any], agent: str) -> dict[str, tuple[int, ...]]:
    """Return the shapes ``agent``'s actor file must have under the manifest's layout."""
    entry = manifest['layout']['agents'][agent]
    in_dim = (manifest['obs_dim'] + manifest['goal_dim'] + len(entry['observed_actuators'])
              + len(mask_agents(manifest)))
    sizes = [in_dim, *manifest['actor']['hidden_sizes'], len(entry['actuators'])]
    shapes = {}
    for k, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        shapes[f'layer{k}.weight'] = (fan_out, fan_in)
        shapes[f'layer{k}.bias'] = (fan_out,)
    return shapes


def normalizer_tensor_shapes(manifest: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """Return the shapes the normalizer file must have."""
    obs, goal = manifest['obs_dim'], manifest['goal_dim']
    return {'obs_mean': (obs,), 'obs_std': (obs,), 'goal_mean': (goal,), 'goal_std': (goal,),
            'clip_obs': (), 'norm_clip': ()}


# -------------------------------------------------------------------------------- inference

class InputNormalizer:
    """The exported obs / goal normalization, in numpy float32."""

    def __init__(self, arrays: Mapping[str, np.ndarray]):
        self.obs_mean, self.obs_std = arrays['obs_mean'], arrays['obs_std']
        self.goal_mean, self.goal_std = arrays['goal_mean'], arrays['goal_std']
        self.clip_obs = np.float32(arrays['clip_obs'].item())
        self.norm_clip = np.float32(arrays['norm_clip'].item())

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Return ``[normalized obs, normalized goal]`` (..., obs_dim + goal_dim) float32."""
        parts = []
        for values, mean, std in ((obs, self.obs_mean, self.obs_std),
                                  (goal, self.goal_mean, self.goal_std)):
            values = np.clip(np.asarray(values, dtype=np.float32), -self.clip_obs,
                             self.clip_obs)
            parts.append(np.clip((values - mean) / std, -self.norm_clip, self.norm_clip))
        return np.concatenate(parts, axis=-1)


class AgentPolicy:
    """One agent's exported actor: ``(obs, goal, prev_actions (20,)[, disabled]) -> actions``.

    Attributes:
        agent: the agent's name.
        actuators: (k,) indices into the action vector of the actuators it commands, in the
            order of its outputs.
        actuator_names: their names (without the ``robot0:`` prefix).
        observed_actuators: indices of the previous actions its actor reads (MAGCLA only).
        fault_input: whether its actor reads the disabled mask.
        fault_agents: the agents of that mask, in its order (empty without ``fault_input``).
        manifest: the model's manifest.
    """

    def __init__(self, agent: str, manifest: Mapping[str, Any],
                 actor: Mapping[str, np.ndarray], normalizer: InputNormalizer):
        entry = manifest['layout']['agents'][agent]
        self.agent = agent
        self.manifest = manifest
        self.actuators = np.asarray(entry['actuators'], dtype=np.int64)
        self.actuator_names = tuple(manifest['actuators'][agent])
        self.observed_actuators = np.asarray(entry['observed_actuators'], dtype=np.int64)
        self.n_actuators = int(manifest['n_actuators'])
        self.obs_dim, self.goal_dim = int(manifest['obs_dim']), int(manifest['goal_dim'])
        self.fault_agents = mask_agents(manifest)
        self.fault_input = bool(self.fault_agents)
        self.normalizer = normalizer
        n_layers = len(actor) // 2
        # Transposed once: a row vector times (in, out) is the forward pass.
        self.layers = [(np.ascontiguousarray(actor[f'layer{k}.weight'].T),
                        actor[f'layer{k}.bias']) for k in range(n_layers)]
        for array in (self.actuators, self.observed_actuators):
            array.setflags(write=False)

    @property
    def action_size(self) -> int:
        """Number of actuators this agent commands."""
        return len(self.actuators)

    def _forward_row(self, x: np.ndarray) -> np.ndarray:
        last = len(self.layers) - 1
        for k, (weight, bias) in enumerate(self.layers):
            x = x @ weight + bias
            x = np.maximum(x, np.float32(0.0)) if k < last else np.tanh(x)
        return x

    def __call__(self, obs: np.ndarray, goal: np.ndarray, prev_actions: np.ndarray,
                 disabled: np.ndarray | None = None) -> np.ndarray:
        """Own actions (k,) for one state, or (n, k) for n states (each row on its own).

        ``disabled``: (len(fault_agents),) or (n, len(fault_agents)), 1 where that agent is
        held open; None: the healthy hand. A mask of another width is refused with a
        :class:`PolicyError`; a model without ``fault_input`` ignores it.
        """
        mask = self._disabled_mask(disabled, np.ndim(obs) == 1, len(np.atleast_2d(obs)))
        obs, goal, prev = (np.asarray(v, dtype=np.float32) for v in (obs, goal, prev_actions))
        single = obs.ndim == 1
        obs, goal, prev = (np.atleast_2d(v) for v in (obs, goal, prev))
        for name, value, width in (('obs', obs, self.obs_dim), ('goal', goal, self.goal_dim),
                                   ('prev_actions', prev, self.n_actuators)):
            if value.ndim != 2 or value.shape[1] != width:
                raise ValueError(f'{self.agent}: {name} must have {width} entries in the last '
                                 f'axis, got shape {value.shape}')
        if not len(obs) == len(goal) == len(prev):
            raise ValueError(f'{self.agent}: obs, goal and prev_actions batch sizes differ: '
                             f'{len(obs)}, {len(goal)}, {len(prev)}')
        inputs = np.concatenate([self.normalizer(obs, goal), prev[:, self.observed_actuators],
                                 mask], axis=1)
        out = np.empty((len(inputs), self.action_size), dtype=np.float32)
        for row in range(len(inputs)):
            out[row] = self._forward_row(inputs[row:row + 1])[0]
        return out[0] if single else out

    def _disabled_mask(self, disabled: np.ndarray | None, single: bool, batch: int
                       ) -> np.ndarray:
        """Return the (batch, len(fault_agents)) float32 mask columns of the actor input."""
        width = len(self.fault_agents)
        if disabled is None or not self.fault_input:
            return np.zeros((batch, width), dtype=np.float32)
        mask = np.asarray(disabled, dtype=np.float32)
        if mask.shape != ((width,) if single else (batch, width)):
            expected = f'({width},)' if single else f'({batch}, {width})'
            raise PolicyError(f'{self.agent}: disabled mask of shape {mask.shape}, expected '
                              f'{expected}: one entry per agent of '
                              f'{", ".join(self.fault_agents)}')
        return np.atleast_2d(mask)


class Policy:
    """Every agent's :class:`AgentPolicy` composed into the full action vector.

    ``fault_input`` and ``fault_agents`` are the model's, as in :class:`AgentPolicy`.
    """

    def __init__(self, agents: Sequence[AgentPolicy], manifest: Mapping[str, Any]):
        self.agents = tuple(agents)
        self.manifest = manifest
        self.n_actuators = int(manifest['n_actuators'])
        self.fault_agents = mask_agents(manifest)
        self.fault_input = bool(self.fault_agents)
        covered = np.concatenate([a.actuators for a in self.agents])
        if sorted(covered.tolist()) != list(range(self.n_actuators)):
            raise PolicyError('the agents of the model do not command every actuator once')

    def __call__(self, obs: np.ndarray, goal: np.ndarray, prev_actions: np.ndarray,
                 disabled: np.ndarray | None = None) -> np.ndarray:
        """Actions (n_actuators,) for one state or (n, n_actuators) for n states.

        ``disabled``: the disabled mask over ``fault_agents`` (see :class:`AgentPolicy`).
        """
        single = np.ndim(obs) == 1
        batch = 1 if single else len(obs)
        actions = np.zeros((batch, self.n_actuators), dtype=np.float32)
        for agent in self.agents:
            actions[:, agent.actuators] = agent(obs, goal, prev_actions, disabled
                                                ).reshape(batch, -1)
        return actions[0] if single else actions


def _checked_normalizer(directory: pathlib.Path, manifest: Mapping[str, Any]
                        ) -> pathlib.Path:
    path = directory / str(manifest.get('normalizer_file', NORMALIZER_FILE))
    _check_tensors(path, normalizer_tensor_shapes(manifest))
    return path


def _checked_actor(directory: pathlib.Path, manifest: Mapping[str, Any], agent: str
                   ) -> pathlib.Path:
    if agent not in manifest['agents']:
        raise PolicyError(f'{directory}: the model has no agent {agent!r} '
                          f'(agents: {", ".join(manifest["agents"])})')
    files = manifest['actor'].get('files') or {}
    name = files.get(agent, agent_file(agent))
    if pathlib.PurePath(name).name != name:
        raise PolicyError(f'{directory}: actor file {name!r} of {agent!r} is not a plain name')
    path = directory / name
    _check_tensors(path, actor_tensor_shapes(manifest, agent))
    return path


def load_agent_policy(directory: str | os.PathLike[str], agent: str,
                      expect: Mapping[str, Any] | None = None) -> AgentPolicy:
    """Load one agent's actor (and only its file), the normalizer and the manifest."""
    directory = pathlib.Path(directory)
    manifest = read_manifest(directory)
    check_expectations(manifest, expect, str(directory))
    actor_path = _checked_actor(directory, manifest, agent)
    normalizer_path = _checked_normalizer(directory, manifest)
    normalizer = InputNormalizer(_load_arrays(normalizer_path))
    return AgentPolicy(agent, manifest, _load_arrays(actor_path), normalizer)


def load_policy(directory: str | os.PathLike[str], expect: Mapping[str, Any] | None = None
                ) -> Policy:
    """Load every agent of a model and compose them into the full action vector."""
    directory = pathlib.Path(directory)
    manifest = read_manifest(directory)
    check_expectations(manifest, expect, str(directory))
    # Every file is checked before any tensor is loaded.
    actor_paths = {a: _checked_actor(directory, manifest, a) for a in manifest['agents']}
    normalizer = InputNormalizer(_load_arrays(_checked_normalizer(directory, manifest)))
    agents = [AgentPolicy(a, manifest, _load_arrays(path), normalizer)
              for a, path in actor_paths.items()]
    return Policy(agents, manifest)
