#!/usr/bin/env bash
# What is left of the study, in one list kept current (each chain_sN.sh records one session's order
# and ends here). Every step resumes from cache and checkpoints (a d3rlpy run does not), so rerunning
# this file continues where it stopped. Never more jobs than cores (results/README.md). Each line
# names only the runs not yet in results/ (a fresh store would otherwise make them again); add
# --dry-run to a step's `combou grid` line to see what a store lacks before running it.
# Bash reads a running script through its open file: change this file only by writing a new one and
# renaming it over this (a new inode), never in place, while a chain runs it.
cd "$(dirname "$0")/.."
export STUDY="${STUDY:-$HOME/combou-study}" WORKERS=1
run() { bash results/run_study.sh "$@"; }
# (The d3rlpy cross-check and issue 17's two sweeps are complete: every run is in results/.)
# CDS+UDS with the UTDS code's rule on walker2d seed 0 (~50 min; hopper's is in results/cds-top).
CDS_ENVS=walker2d run cdstop
run report
