#!/usr/bin/env bash
# The order session 15 (2026-12-22 10:22-, AMD EPYC family 25 (Zen 3); session 14's store survived,
# walker2d's data and seed-2 models with it) ran the study in: `chain_rest.sh` as it stood at 6c31c36.
#   10:22  walker2d seed 1's ablations (R[L] 89 s, P[L] and P[L∪U] 203 s, then v1_ustarts and v2_lstarts
#          two at a time, ~2,450 s each beside a fresh-clone test suite for part of it);
#   11:03  walker2d's four model-free baselines as two one-worker lanes, then the rest of chain_rest.sh.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}"
STARTS_SEEDS=1 WORKERS=2 bash results/run_study.sh starts
# then what is left of the study (kept current in one list)
bash results/chain_rest.sh
