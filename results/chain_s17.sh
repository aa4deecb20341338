#!/usr/bin/env bash
# Session 17's order, on a fresh store (session 16's was gone with its machine): d3rlpy's walker2d
# b1 and UDS seed 0 first, one per lane (~1 h+ each, not resumable, so they start the session), then
# the label-budget runs results/ lacks (v3 seed 1 at 1k; b1 seed 0 at 100k), then chain_rest.sh.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
bash bench/setup_d3rlpy.sh  # once, before the two lanes (both would build it)
( CROSS_ENVS=walker2d CROSS_SEEDS=0 CROSS_VARIANTS=b1 run crosscheck
  SWEEPS=label-budget SWEEP_VARIANTS=v3 SWEEP_SEEDS=1 LB_POINTS=1000 run sweeps
) &
CROSS_ENVS=walker2d CROSS_SEEDS=0 CROSS_VARIANTS=uds run crosscheck
SWEEPS=label-budget SWEEP_VARIANTS=b1 SWEEP_SEEDS=0 LB_POINTS=100000 run sweeps
wait
exec bash results/chain_rest.sh
