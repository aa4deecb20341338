#!/usr/bin/env bash
# The order session 13 (2026-12-22 05:00, AMD EPYC Zen 1; session 12's store survived) ran
# run_study.sh's steps in, then what is left. Each line resumes from cache and checkpoints.
#   05:02  hopper b2, v1, v2, v3 seed 2, one launch with two workers (they share one P[L∪U] and
#          one R[L]); hopper's U is cached from session 12;
#   then   hopper cql_uds and cds_uds seed 1 (issue 15; model-free).
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}"
GRID_ENVS=hopper GRID_SEEDS=2 GRID_VARIANTS="b2 v1 v2 v3" WORKERS=2 bash results/run_study.sh grid
BASE_ENVS=hopper BASE_SEEDS=1 BASE_VARIANTS="cql_uds cds_uds" WORKERS=2 bash results/run_study.sh baselines
# then what is left of the study (kept current in one list)
bash results/chain_rest.sh
