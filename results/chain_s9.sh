#!/usr/bin/env bash
# The order session 9 (2026-12-16 19:00, the same machine as session 8, whose lanes had stopped at its
# end) ran run_study.sh's steps in (setsid nohup bash results/chain_s9.sh > $STUDY/chain_s9.log 2>&1 &).
# Each line resumes from cache and checkpoints, so rerunning this file continues where it stopped.
#   19:02  walker2d seed 0's v2 and v3 resumed from their checkpoints (epochs 72 and 62);
#   then hopper b1 first, in two one-worker lanes: its three fp32 seeds are the grid's, the fp32 arm of
#   the bf16 parity and the chosen candidate's curve (sessions 5-7's hopper runs left numbers, not
#   curves), so issue 18's parity and issue 13's candidate comparison follow them.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
GRID_ENVS=walker2d GRID_SEEDS=0 WORKERS=2 run grid
( GRID_ENVS=hopper GRID_VARIANTS=b1 GRID_SEEDS=1 run grid  # resumes from epoch 20
  PAR_SEEDS=1 run parity
  run candidates ) &
GRID_ENVS=hopper GRID_VARIANTS=b1 GRID_SEEDS="0 2" run grid
PAR_SEEDS=2 run parity
BASE_VARIANTS=bc run baselines
wait
export WORKERS=2
GRID_ENVS=walker2d GRID_SEEDS=1 run grid
GRID_ENVS=walker2d GRID_SEEDS=2 run grid
GRID_ENVS=hopper GRID_SEEDS="0 1 2" run grid
BASE_VARIANTS="cql_uds cds_uds" run baselines
run sweeps
run report
