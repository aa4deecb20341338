#!/usr/bin/env bash
# The order session 10 (2026-12-21 17:55, a fresh AMD EPYC Zen 1 machine: no store, so the data and the
# walker2d models were made again here) ran run_study.sh's steps in. Two one-worker lanes
# (setsid nohup bash ... &): lane 1 from 17:56, beside the fresh-clone CI (which runs one test process);
# lane 2 from 18:35, when the CI and the Zen 1 benchmark had ended. Each line resumes from cache and
# checkpoints, so rerunning this file continues where it stopped.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
( GRID_ENVS=walker2d GRID_SEEDS=1 GRID_VARIANTS="b2 b1" run grid
  GRID_ENVS=walker2d GRID_SEEDS=2 GRID_VARIANTS="b2 b1" run grid ) &
GRID_ENVS=walker2d GRID_SEEDS=1 GRID_VARIANTS="v2 v3 v1" run grid
GRID_ENVS=walker2d GRID_SEEDS=2 GRID_VARIANTS="v2 v3 v1" run grid
wait
# then chain_s9.sh's rest: hopper's 12 runs, the baselines, the sweeps, d3rlpy, the report
export WORKERS=2
GRID_ENVS=hopper GRID_SEEDS="0 1 2" run grid
BASE_VARIANTS="cql_uds cds_uds" run baselines
run sweeps
run crosscheck
run report
