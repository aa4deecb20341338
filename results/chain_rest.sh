#!/usr/bin/env bash
# What is left of the study, in one list kept current (each chain_sN.sh records one session's order
# and ends here). Every step resumes from cache and checkpoints (a d3rlpy run does not), so rerunning
# this file continues where it stopped. Two workers: never more jobs than cores (results/README.md).
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=2
run() { bash results/run_study.sh "$@"; }
GRID_ENVS=walker2d GRID_SEEDS=2 run grid
STARTS_SEEDS=2 run starts  # walker2d seed 2's models, just made: U in the batch vs rollouts from U
GRID_ENVS=hopper GRID_SEEDS="0 1 2" run grid
BASE_VARIANTS="cql_uds cds_uds" run baselines
run sweeps
STARTS_SEEDS=1 run starts  # a second seed of the ablation
run crosscheck  # d3rlpy's hopper UDS seed 1 and walker2d
run report
