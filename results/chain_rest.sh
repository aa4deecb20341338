#!/usr/bin/env bash
# What is left of the study, in one list kept current (each chain_sN.sh records one session's order
# and ends here). Every step resumes from cache and checkpoints (a d3rlpy run does not), so rerunning
# this file continues where it stopped. Two workers: never more jobs than cores (results/README.md).
# Each line names only the runs not yet in results/ (a fresh store would otherwise make them again).
# Bash reads a running script through its open file: change this file only by writing a new one and
# renaming it over this (a new inode), never in place, while a chain runs it.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=2
run() { bash results/run_study.sh "$@"; }
# Walker2d first: one data set for its four model-free baselines (its ablations, seeds 1-2, are in).
# Walker2d's four baselines as two one-worker lanes of two runs each: one two-worker launch per
# variant would leave a core idle for the odd run of each (cql_uds has seeds 0 and 2 in).
( BASE_ENVS=walker2d BASE_SEEDS=1 BASE_VARIANTS=cql_uds WORKERS=1 run baselines
  BASE_ENVS=walker2d BASE_SEEDS=2 BASE_VARIANTS=cds_uds WORKERS=1 run baselines ) &
BASE_ENVS=walker2d BASE_SEEDS="0 1" BASE_VARIANTS=cds_uds WORKERS=1 run baselines
wait
BASE_ENVS=hopper BASE_SEEDS="1 2" BASE_VARIANTS=cds_uds run baselines  # seed 0 is in, and cql_uds's three
run sweeps
GRID_ENVS=hopper GRID_SEEDS=0 GRID_VARIANTS="b2 v1 v2 v3" run grid  # again, for the curves `earlier/` lacks
run crosscheck  # d3rlpy's hopper UDS seed 1 and walker2d
run cdstop  # CDS+UDS with the UTDS code's top-fraction rule, seed 0 on both envs
run report
