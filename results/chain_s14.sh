#!/usr/bin/env bash
# The order session 14 (2026-12-22 07:23-09:52, AMD EPYC family 25 (Zen 3); session 13's store was
# lost, and with it hopper cql_uds / cds_uds seed 1 at epochs ~90 of 100) ran run_study.sh's steps in.
# Walker2d seed 2 first: its five grid runs and two ablations share one P[L∪U] that one session can
# make and use. Each line resumes from cache and checkpoints.
#   07:23  the grid's walker2d seed 2: data, P[L], P[L∪U], R[L], then b1 b2 v1 v2 v3 two at a time
#          (relaunched at 07:53 from a new commit; b1 and b2 resumed from epochs 26 and 16);
#   08:48  once only v3 was left, a second lane by hand (one worker, the same snapshot and flags):
#          `combou grid --envs walker2d --seeds 2 --variants v1_ustarts`, then `--variants cql_uds`;
#   09:15  the ablations' step (v1_ustarts joined the hand lane's run; v2_lstarts ran here);
#   09:47  the chain stopped at the start of hopper's data (nothing after it could land this session).
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}"
GRID_ENVS=walker2d GRID_SEEDS=2 WORKERS=2 bash results/run_study.sh grid
STARTS_SEEDS=2 WORKERS=2 bash results/run_study.sh starts
BASE_ENVS=walker2d BASE_SEEDS=2 BASE_VARIANTS=cql_uds WORKERS=1 bash results/run_study.sh baselines
# then what is left of the study (kept current in one list)
bash results/chain_rest.sh
