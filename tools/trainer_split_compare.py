"""Compare two continued run folders: every checkpoint tensor, its metadata, replay, CSV.

    .venv/bin/python tools/trainer_split_compare.py /tmp/rf/old /tmp/rf/new

The second half of ``tools/trainer_split_check.sh``, which continues one real run folder with
the code before and after the training package's split; its output is in
``results/trainer-split-resume-check/compare.txt``.
"""
from __future__ import annotations

import hashlib
import json
import pathlib
import sys


def files_digest(folder: pathlib.Path) -> str:
    """Return one SHA-256 over the names and bytes of every file under ``folder``."""
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob('*') if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + path.read_bytes())
    return digest.hexdigest()


def progress_rows(folder: pathlib.Path) -> list[list[str]]:
    """Return progress.csv's rows without their wall time (the fifth column)."""
    return [row.split(',')[:4] + row.split(',')[5:]
            for row in (folder / 'progress.csv').read_text().split()]


def main(argv: list[str]) -> int:
    """Print what differs between the run folders ``argv[0]`` and ``argv[1]``."""
    import torch
    from safetensors import safe_open

    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    old, new = (pathlib.Path(a) for a in argv)
    a = safe_open(str(old / 'checkpoint.safetensors'), 'pt')
    b = safe_open(str(new / 'checkpoint.safetensors'), 'pt')
    assert set(a.keys()) == set(b.keys())
    different = [k for k in a.keys() if not torch.equal(a.get_tensor(k), b.get_tensor(k))]
    print(f'{len(list(a.keys()))} checkpoint tensors, {len(different)} different: {different}')
    ma, mb = (json.loads(x.metadata()['magcla_json']) for x in (a, b))
    print('checkpoint metadata differs only in:', sorted(k for k in ma if ma[k] != mb[k]))
    same_replay = files_digest(old / 'replay') == files_digest(new / 'replay')
    print('replay chunks identical:', same_replay)
    same_run = (old / 'run.json').read_bytes() == (new / 'run.json').read_bytes()
    print('run.json identical:', same_run)
    print('progress.csv identical but wall_time_s:', progress_rows(old) == progress_rows(new))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
