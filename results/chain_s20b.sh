#!/usr/bin/env bash
# Session 20's second order, replacing chain_s20.sh's lanes (killed; their two grids run on): as
# each of those grids ends (LB_PID: label-budget v3 seed 1 at 100k; UQ_PID: U-quality v3 seed 1 at
# medium, then medium-replay), one seed of U-quality's b1 starts in its lane. chain_rest.sh would run
# both b1 seeds one after the other in one lane and cdstop in the other: that does not fit the session,
# and cdstop is not part of issue 17. cdstop waits for a later session.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
lane() {  # lane PID SEED: once PID has ended, b1 seed SEED of the U-quality sweep
  while kill -0 "$1" 2>/dev/null; do sleep 20; done
  SWEEPS=u-quality SWEEP_VARIANTS=b1 SWEEP_SEEDS="$2" bash results/run_study.sh sweeps
}
lane "${LB_PID:?}" 0 &
lane "${UQ_PID:?}" 1 &
wait
