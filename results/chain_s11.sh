#!/usr/bin/env bash
# The order session 11 (2026-12-21 21:29, a fresh AMD EPYC Zen 1 machine again: no store, so walker2d's
# data and seed-1 models were made once more) ran run_study.sh's steps in, then what is left. Each line
# resumes from cache and checkpoints, so rerunning this file continues where it stopped.
#   21:29  walker2d v2, v3 seed 1, one launch with two workers (they share the data and P[L∪U]);
#   22:23  walker2d cql_uds seed 0, a third job (model-free: only L and U, both cached);
#   22:53  walker2d cds_uds seed 0, a fourth.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}"
run() { bash results/run_study.sh "$@"; }
GRID_ENVS=walker2d GRID_SEEDS=1 GRID_VARIANTS="v2 v3" WORKERS=2 run grid &
BASE_ENVS=walker2d BASE_SEEDS=0 BASE_VARIANTS=cql_uds WORKERS=1 run baselines &
BASE_ENVS=walker2d BASE_SEEDS=0 BASE_VARIANTS=cds_uds WORKERS=1 run baselines
wait
# then what is left of the study (kept current in one list)
bash results/chain_rest.sh
