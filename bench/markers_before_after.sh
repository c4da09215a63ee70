#!/bin/bash
# The simulator's step cost before and after the mesh markers, with bench/bench_graph.py:
# lockstep, 20 episodes, markers every step (1) and never (0, the reference), the two trees
# alternately, three rounds. Trees: git archive e4e6ed8 (before: spheres and lines) and
# git archive 1083608 (after: mesh markers), each unpacked into a folder.
#   flock /tmp/magcla-heavy.lock bench/markers_before_after.sh /tmp/old /tmp/new \
#       results/bench-2026-12-25-markers
# (ROUNDS="4 5 6" for more rounds.) Outputs: OUT/r2-<old|new>-m<every>-<round>.txt.
BEFORE=${1:?the before tree} AFTER=${2:?the after tree}
OUT=$(mkdir -p "${3:?the output folder}" && cd "$3" && pwd)
for round in ${ROUNDS:-1 2 3}; do
  for every in 1 0; do
    for tree in old new; do
      if [ $tree = old ]; then dir=$BEFORE; else dir=$AFTER; fi
      (cd $dir && PYTHONPATH=$dir /work/main/.venv/bin/python bench/bench_graph.py \
        --skip-realtime --lockstep-episodes 20 --markers-every $every) \
        > $OUT/r2-$tree-m$every-$round.txt 2>&1
    done
  done
done
