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
# Lane 1 (~8 h): the last cross-check of hopper, the CDS rule comparison, then the U-quality sweep.
# A d3rlpy run (~1 h) does not resume: it starts early in a session.
( CROSS_ENVS=hopper CROSS_VARIANTS=uds run crosscheck  # d3rlpy's hopper UDS seed 1; the rest is in
  run cdstop  # CDS+UDS with the UTDS code's top-fraction rule, seed 0 on both envs
  SWEEPS=u-quality run sweeps  # issue 17: 12 runs, with their data and models
) &
# Lane 2 (~10 h): the label-budget sweep (8 runs; its 10k point is the main grid's), hopper seed 0's
# b2-v3 again for the curves `earlier/` lacks (4), then d3rlpy's walker2d b1 and UDS, seeds 0-1.
SWEEPS=label-budget run sweeps
GRID_ENVS=hopper GRID_SEEDS=0 GRID_VARIANTS="b2 v1 v2 v3" run grid
CROSS_ENVS=walker2d run crosscheck  # BC's rows are in
wait
run report
