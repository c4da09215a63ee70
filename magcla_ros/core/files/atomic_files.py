"""Crash-safe files: atomic writes, and checks that an output path can be written.

Every file the trainer, the exporter and the commands write goes through
:func:`atomic_write_bytes`: the bytes land in a temporary file in the same folder, are
fsync'ed, and ``os.replace`` puts them in place, so a reader (or a resumed run) sees either the
old file or the complete new one, never half of it. A crash leaves at most a stray ``.tmp-*``
file, which loaders ignore.

Only the standard library: the policy loader and the agent nodes use it, and they run without
torch (:mod:`magcla_ros.core.files.checkpoint` holds what needs it).
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
from typing import Any, Mapping


def fsync_directory(directory: pathlib.Path) -> None:
    """Flush a folder's entry list, so a rename into it survives a power cut."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return  # some filesystems do not open folders; the rename is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def output_file_problem(path: str | os.PathLike[str]) -> str | None:
    """Say why ``path`` cannot be written as a file, or None.

    Commands check their output paths with it before long work (a 100-trial evaluation), so a
    typo does not throw the results away at the end. Missing folders are fine: the writers
    create them.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        return f'{path} is a folder, not a file'
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f'{ancestor} is not a folder'
    if not os.access(ancestor, os.W_OK | os.X_OK):
        return f'cannot write in {ancestor}'
    return None


def output_options_problem(options: Mapping[str, str | os.PathLike[str] | None]) -> str | None:
    """Say which output option (``{'--json': path, ...}``, unset ones None) cannot be written."""
    for option, path in options.items():
        problem = path and output_file_problem(path)
        if problem:
            return f'{option}: {problem}'
    return None


def _umask() -> int:
    # Linux says it in /proc without changing it; os.umask() can only be read by setting it,
    # which would race with files other threads create meanwhile.
    try:
        for line in pathlib.Path('/proc/self/status').read_text().splitlines():
            if line.startswith('Umask:'):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


def file_mode() -> int:
    """Return the mode ``open()`` gives a new file under this process's umask (0644 usually)."""
    return 0o666 & ~_umask()


def folder_mode() -> int:
    """Return the mode ``mkdir()`` gives a new folder under this umask (0755 usually)."""
    return 0o777 & ~_umask()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, replace)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp_name = tempfile.mkstemp(prefix=f'.tmp-{path.name}.', dir=path.parent)
    try:
        # mkstemp makes the file 0600; results and plots are for others to read too. Best
        # effort: some filesystems (vfat, some network mounts) refuse modes, not the write.
        try:
            os.fchmod(fd, file_mode())
        except OSError:
            pass
        with os.fdopen(fd, 'wb') as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temp_name, path)
    except BaseException:
        try:
            os.unlink(temp_name)
        except FileNotFoundError:
            pass
        raise
    fsync_directory(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> pathlib.Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode('utf-8'))


def atomic_write_json(path: str | os.PathLike[str], data: Any) -> pathlib.Path:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + '\n')
