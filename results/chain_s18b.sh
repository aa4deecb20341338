#!/usr/bin/env bash
# Session 18's second order (it replaced chain_s18.sh's after d3rlpy's walker2d seed 1 closed the
# cross-check at 12:45): hopper seed 0's b2, v1, v2 and v3 again, for the curves `earlier/` lacks (the
# last gap of issue 13's results/), two at a time: b2 and v1 in one lane at once; v2 and v3 in the
# other once the U-quality run already under way (v3 seed 0, random U; WAIT_PID, its grid) is done.
# Then chain_rest.sh, where every run done here is a cache hit.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
( while [ -n "${WAIT_PID:-}" ] && kill -0 "$WAIT_PID" 2>/dev/null; do sleep 20; done
  GRID_ENVS=hopper GRID_SEEDS=0 GRID_VARIANTS="v2 v3" run grid
) &
GRID_ENVS=hopper GRID_SEEDS=0 GRID_VARIANTS="b2 v1" run grid
wait
exec bash results/chain_rest.sh
