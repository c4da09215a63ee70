"""Where the shipped models are, and which one is the default of a task.

A model named by a relative path that is no folder below the current one
(``models/block-magcla-sher-paper-4w``, as ``config/graph.yaml`` names the shipped default) is
looked up in the package, in order:

1. the source tree this module lives in (a checkout, the venv's editable install);
2. ``share/magcla_ros`` of the package as the ament index finds it
   (``ament_index_python.get_package_share_directory``: a colcon install, after sourcing it);
3. ``share/magcla_ros`` under ``sys.prefix`` (a pip install).

``agent_node``, ``magcla launch``, ``magcla demo`` and ``launch/magcla.launch.py`` all find
models with :func:`find_model`, so ``models/block-magcla-sher`` means the same model from any
folder. No ROS here (the ament index is a plain Python package).
"""
from __future__ import annotations

import os
import pathlib
import sys

from magcla_ros.core.files.config import load_yaml
from magcla_ros.core.learning.policy import PolicyError, read_manifest

PACKAGE_NAME = 'magcla_ros'


def package_roots() -> list[pathlib.Path]:
    """Return the folders holding the package's data (``models/``), in search order."""
    roots = []
    # This file is magcla_ros/core/files/shipped.py: parents[3] is a checkout's root.
    source_tree = pathlib.Path(__file__).resolve().parents[3]
    if (source_tree / 'package.xml').is_file() and (source_tree / 'setup.py').is_file():
        roots.append(source_tree)
    try:
        from ament_index_python.packages import get_package_share_directory
        roots.append(pathlib.Path(get_package_share_directory(PACKAGE_NAME)))
    except (ImportError, LookupError, ValueError):  # no ament index, or not registered in it
        pass
    roots.append(pathlib.Path(sys.prefix) / 'share' / PACKAGE_NAME)
    unique: list[pathlib.Path] = []
    for root in roots:
        if root not in unique:
            unique.append(root)
    return unique


def find_model(name: str | os.PathLike[str]) -> pathlib.Path:
    """Return the model folder ``name``: as given if it is a folder, else the package's.

    ``PolicyError`` names every place looked in when none holds it.
    """
    path = pathlib.Path(name).expanduser()
    if path.is_dir() or path.is_absolute():
        return path  # a missing absolute folder: read_manifest says so, naming it
    tried = [pathlib.Path.cwd() / path]
    for root in package_roots():
        candidate = root / path
        if candidate.is_dir():
            return candidate
        if candidate not in tried:  # in the source tree, the working folder is often its root
            tried.append(candidate)
    raise PolicyError(f'no model folder {str(name)!r}: looked in '
                      + ', '.join(str(p) for p in tried))


def default_model(task: str | None = None) -> pathlib.Path:
    """Return the shipped default policy (``graph.yaml`` ``launch.model``), found by find_model.

    With ``task``, refuse (``PolicyError``) when the shipped policy is of another task: then
    there is no default and the caller must name a model.
    """
    launch = (load_yaml('graph.yaml').get('launch') or {}).get('ros__parameters') or {}
    name = launch.get('model')
    if not name:
        raise PolicyError('no default model: graph.yaml sets no launch.model')
    path = find_model(name)
    if task:
        shipped_task = read_manifest(path).get('task')
        if shipped_task != task:
            raise PolicyError(f'no shipped policy for task {task}: the default model {path} '
                              f'is of task {shipped_task}; name an exported model')
    return path
