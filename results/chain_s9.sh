#!/usr/bin/env bash
# The order session 9 (2026-12-16 19:00, the same machine as session 8, whose lanes had stopped at its
# end) ran run_study.sh's steps in (setsid nohup bash results/chain_s9.sh > $STUDY/chain_s9.log 2>&1 &).
# Each line resumes from cache and checkpoints, so rerunning this file continues where it stopped.
#   19:02  walker2d seed 0's v2 and v3 resumed from their checkpoints (epochs 72 and 62);
#   19:13  hopper b1 first, in two one-worker lanes: its three fp32 seeds are the grid's, the fp32 arm
#          of the bf16 parity and the chosen candidate's curve (sessions 5-7's hopper runs left numbers,
#          not curves); then the parity's three bf16 seeds, the 256x256 candidate, bc and d3rlpy's
#          hopper seed 1, then walker2d seed 1 split over the two lanes.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
GRID_ENVS=walker2d GRID_SEEDS=0 WORKERS=2 run grid
( GRID_ENVS=hopper GRID_VARIANTS=b1 GRID_SEEDS=1 run grid  # resumes from epoch 20
  PAR_SEEDS=1 run parity
  run candidates
  CROSS_ENVS=hopper CROSS_VARIANTS=b1 run crosscheck  # d3rlpy's hopper b1 seed 1, the cross-check's
  # second seed (~65 min; a d3rlpy run does not resume, and UDS's would not have ended in the session)
  GRID_ENVS=walker2d GRID_SEEDS=1 GRID_VARIANTS="b1 b2" run grid ) &
GRID_ENVS=hopper GRID_VARIANTS=b1 GRID_SEEDS="0 2" run grid
PAR_SEEDS=2 run parity
PAR_SEEDS=0 run parity  # session 7's bf16 seed 0 left numbers only (results/README.md)
BASE_VARIANTS=bc run baselines
GRID_ENVS=walker2d GRID_SEEDS=1 GRID_VARIANTS="v1 v2 v3" run grid
wait
# then what is left of the study (kept current in one list)
bash results/chain_rest.sh
