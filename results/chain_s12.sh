#!/usr/bin/env bash
# The order session 12 (2026-12-22 02:05, a fresh AMD EPYC Zen 1 machine: no store again) ran
# run_study.sh's steps in, then what is left. Each line resumes from cache and checkpoints.
#   02:05  hopper b2, v1, v2, v3 seed 1, one launch with two workers: the four share one U, one
#          P[L∪U] and one R[L], so a session can make its models and land its runs (hopper b1 has 3 seeds);
#   then   hopper cql_uds and cds_uds seed 0 (issue 15; model-free: only L and U, both cached).
#   04:41  on into chain_rest.sh (walker2d seed 2's data), stopped there: the session's end.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}"
GRID_ENVS=hopper GRID_SEEDS=1 GRID_VARIANTS="b2 v1 v2 v3" WORKERS=2 bash results/run_study.sh grid
BASE_ENVS=hopper BASE_SEEDS=0 BASE_VARIANTS="cql_uds cds_uds" WORKERS=2 bash results/run_study.sh baselines
# then what is left of the study (kept current in one list)
bash results/chain_rest.sh
