#!/usr/bin/env bash
# What is left of the study, in one list kept current (each chain_sN.sh records one session's order
# and ends here). Every step resumes from cache and checkpoints (a d3rlpy run does not), so rerunning
# this file continues where it stopped. Two lanes of one worker: never more jobs than cores
# (results/README.md). Each line names only the runs not yet in results/ (a fresh store would
# otherwise make them again).
# Bash reads a running script through its open file: change this file only by writing a new one and
# renaming it over this (a new inode), never in place, while a chain runs it.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
# Lane 1: hopper cds_uds seed 1 (seed 0 is in), then the runs that finish the cross-checks and the
# CDS rule comparison. A d3rlpy run (~1 h) does not resume: it starts early in a session.
( BASE_ENVS=hopper BASE_SEEDS=1 BASE_VARIANTS=cds_uds run baselines
  CROSS_ENVS=hopper CROSS_VARIANTS=uds run crosscheck  # d3rlpy's hopper UDS seed 1; the rest is in
  run cdstop  # CDS+UDS with the UTDS code's top-fraction rule, seed 0 on both envs
  CROSS_ENVS=walker2d run crosscheck  # d3rlpy's walker2d b1 and UDS, seeds 0-1 (BC's rows are in)
  GRID_ENVS=hopper GRID_SEEDS=0 GRID_VARIANTS="b2 v1" run grid  # again, for the curves `earlier/` lacks
) &
# Lane 2: hopper cds_uds seed 2, then the sweeps (issue 17: 20 runs and their data and models).
BASE_ENVS=hopper BASE_SEEDS=2 BASE_VARIANTS=cds_uds run baselines
run sweeps
GRID_ENVS=hopper GRID_SEEDS=0 GRID_VARIANTS="v2 v3" run grid
wait
run report
