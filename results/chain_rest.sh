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
# (The d3rlpy cross-check is complete: every row is in results/crosscheck.csv.)
# Lane 1 (~2 h): the U-quality sweep's v3 seed 1 at all three points (seed 0's are in results/), then
# CDS+UDS with the UTDS code's rule on walker2d seed 0.
( SWEEPS=u-quality SWEEP_VARIANTS=v3 SWEEP_SEEDS=1 run sweeps
  CDS_ENVS=walker2d run cdstop
) &
# Lane 2 (~2 h): the label-budget v3 runs at 100k (b1's are in results/), then the U-quality sweep's
# b1 (b1 reads no U, so its two runs, one per seed, serve all three points).
( SWEEPS=label-budget SWEEP_VARIANTS=v3 LB_POINTS=100000 run sweeps
  SWEEPS=u-quality SWEEP_VARIANTS=b1 run sweeps
) &
wait
run report
