#!/usr/bin/env bash
# Session 18's order, on a fresh store (session 17's was gone with its machine; this one is an AMD
# EPYC of family 25, Zen 3): d3rlpy's walker2d b1 and UDS seed 1 first, one per lane (not resumable,
# so they start the session; they close issue 13's cross-check at 2 seeds), then issue 17's sweeps:
# lane 1 the U-quality sweep's v3 seed 0 at its three U points (the sweep's content; b1 after them),
# lane 2 the label-budget runs results/ lacks, v3 seed 1 at 1k first (it completes the 1k point);
# then chain_rest.sh, where every run done here is a cache hit.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
bash bench/setup_d3rlpy.sh  # once, before the two lanes (both would build it)
( CROSS_ENVS=walker2d CROSS_SEEDS=1 CROSS_VARIANTS=b1 run crosscheck
  SWEEPS=u-quality SWEEP_VARIANTS=v3 SWEEP_SEEDS=0 run sweeps
  SWEEPS=u-quality SWEEP_VARIANTS=b1 SWEEP_SEEDS=0 run sweeps
) &
CROSS_ENVS=walker2d CROSS_SEEDS=1 CROSS_VARIANTS=uds run crosscheck
SWEEPS=label-budget SWEEP_VARIANTS=v3 SWEEP_SEEDS=1 LB_POINTS=1000 run sweeps
SWEEPS=label-budget SWEEP_VARIANTS="b1 v3" SWEEP_SEEDS=0 LB_POINTS=100000 run sweeps
wait
exec bash results/chain_rest.sh
