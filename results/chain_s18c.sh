#!/usr/bin/env bash
# Session 18's third order (it took over from chain_s18b.sh at 13:10, whose lanes went on: b2/v1's
# lane would have idled from its end until v2/v3's was done, since chain_s18b waits for both). Each lane waits for the process of chain_s18b's lane it follows (WAIT_A: the b2/v1 grid's
# run_study.sh; WAIT_B: the v2/v3 lane), then: after b2/v1, the label-budget runs (v3 seed 1 at 1k,
# which completes the 1k point; then 100k); after v2/v3, the U-quality sweep's v3 seed 0, b1 after.
# Then chain_rest.sh, where every run done here is a cache hit.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
after() { while [ -n "${1:-}" ] && kill -0 "$1" 2>/dev/null; do sleep 20; done; }
( after "${WAIT_B:-}"
  SWEEPS=u-quality SWEEP_VARIANTS=v3 SWEEP_SEEDS=0 run sweeps
  SWEEPS=u-quality SWEEP_VARIANTS=b1 SWEEP_SEEDS=0 run sweeps
) &
after "${WAIT_A:-}"
SWEEPS=label-budget SWEEP_VARIANTS=v3 SWEEP_SEEDS=1 LB_POINTS=1000 run sweeps
SWEEPS=label-budget SWEEP_VARIANTS="b1 v3" SWEEP_SEEDS=0 LB_POINTS=100000 run sweeps
wait
exec bash results/chain_rest.sh
