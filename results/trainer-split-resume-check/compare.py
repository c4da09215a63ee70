"""Compare two continued run folders: every checkpoint tensor, its metadata, replay, CSV."""
import hashlib
import json
import pathlib
import sys

import torch
from safetensors import safe_open

old, new = (pathlib.Path(a) for a in sys.argv[1:3])
a = safe_open(str(old / 'checkpoint.safetensors'), 'pt')
b = safe_open(str(new / 'checkpoint.safetensors'), 'pt')
assert set(a.keys()) == set(b.keys())
different = [k for k in a.keys() if not torch.equal(a.get_tensor(k), b.get_tensor(k))]
print(f'{len(list(a.keys()))} checkpoint tensors, {len(different)} different: {different}')
ma, mb = (json.loads(x.metadata()['magcla_json']) for x in (a, b))
print('checkpoint metadata differs only in:', sorted(k for k in ma if ma[k] != mb[k]))


def files_digest(folder: pathlib.Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob('*') if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + path.read_bytes())
    return digest.hexdigest()


print('replay chunks identical:', files_digest(old / 'replay') == files_digest(new / 'replay'))
print('run.json identical:', (old / 'run.json').read_bytes() == (new / 'run.json').read_bytes())
rows = [[r.split(',')[:4] + r.split(',')[5:] for r in (f / 'progress.csv').read_text().split()]
        for f in (old, new)]
print('progress.csv identical but wall_time_s:', rows[0] == rows[1])
