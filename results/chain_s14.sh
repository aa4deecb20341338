#!/usr/bin/env bash
# The order session 14 (2026-12-22 07:25, AMD EPYC Zen 1; session 13's store was lost, and with it
# hopper cql_uds / cds_uds seed 1 at epochs ~90 of 100) ran run_study.sh's steps in: walker2d seed 2
# first, whose five grid runs and two ablations share one P[L∪U] that this session can make and use
# (chain_rest.sh's first two steps), then the rest of chain_rest.sh. Each line resumes from cache.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}"
bash results/chain_rest.sh
