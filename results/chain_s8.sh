#!/usr/bin/env bash
# The order session 8 (2026-12-16, a fresh machine) ran run_study.sh's steps in, as background lanes
# (setsid nohup bash results/chain_s8.sh > $STUDY/chain_s8.log 2>&1 &). Each line resumes from cache and
# checkpoints, so rerunning this file continues where a killed machine stopped.
#   15:50  walker2d seed 0, all five variants (the profile's 1-step Walker2d rollouts then); b1 diverged
#          at epoch 28, and at 17:00 the launch was stopped with b2 and v1 at epochs 67 and 81;
#   16:10  hopper b1 seeds 1-2 in fp32 beside it (stopped at epoch 20 of seed 1 to free a core);
#   16:38  walker2d b1 seed 0 with 5-step rollouts (--name walker-horizon5), which held;
#   17:05  the profile moved to 5 steps on Walker2d, and from then on:
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}"
run() { bash results/run_study.sh "$@"; }
WORKERS=1 run stability &                 # the 1-step arm's last epochs (walker-horizon1)
GRID_ENVS=walker2d GRID_SEEDS=0 run grid  # walker2d seed 0 at the 5-step profile (b1: the walker-horizon5 run)
wait
WORKERS=1 BASE_VARIANTS=bc run baselines
GRID_ENVS=walker2d GRID_SEEDS=1 run grid
GRID_ENVS=hopper GRID_VARIANTS=b1 GRID_SEEDS="1 2" WORKERS=1 run grid
PAR_SEEDS="1 2" run parity
run candidates
GRID_ENVS=walker2d GRID_SEEDS=2 run grid
GRID_ENVS=hopper GRID_SEEDS="0 1 2" run grid
run report
