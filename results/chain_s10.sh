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
# then what is left of the study (kept current in one list)
bash results/chain_rest.sh
