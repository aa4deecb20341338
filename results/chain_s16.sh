#!/usr/bin/env bash
# Session 16's chain (AMD EPYC family 25): the walker2d lanes of chain_s15.sh had landed, and session
# 15's end stopped hopper cds_uds seeds 1-2 at epochs 7 and 6 (they resume from checkpoints).
# Everything left is chain_rest.sh's, as it stood at this commit.
exec bash "$(dirname "$0")/chain_rest.sh"
