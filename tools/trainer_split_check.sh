#!/bin/bash
# A real (paper-preset) run folder written by the pre-split code resumes bit-exactly.
# The old code: git worktree add /tmp/oldcode d26ad92 (the commit before the split).
# Then: .venv/bin/python tools/trainer_split_compare.py /tmp/rf/old /tmp/rf/new
set -e
PY=/work/main/.venv/bin/python
R=/tmp/rf; rm -rf $R; mkdir -p $R
ARGS="train --task block --algo magcla --replay sher --seed 0 --preset paper --no-progress --threads 1 --env-threads 1"
cd /tmp
echo "old code, epoch 1: $(date -u +%T)"
PYTHONPATH=/tmp/oldcode $PY -m magcla_ros.cli $ARGS --epochs 1 --run-dir $R/first
cp -a $R/first $R/old; cp -a $R/first $R/new
echo "old code continues: $(date -u +%T)"
PYTHONPATH=/tmp/oldcode $PY -m magcla_ros.cli $ARGS --epochs 2 --run-dir $R/old --resume
echo "new code continues: $(date -u +%T)"
(cd /work/main && $PY -m magcla_ros.cli $ARGS --epochs 2 --run-dir $R/new --resume)
echo "done: $(date -u +%T)"
sha256sum $R/old/checkpoint.safetensors $R/new/checkpoint.safetensors
for d in old new; do cut -d, -f1-4,6- $R/$d/progress.csv | sha256sum; done
