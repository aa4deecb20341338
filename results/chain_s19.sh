#!/usr/bin/env bash
# Session 19's order: chain_rest.sh as it stands (its lanes rebalanced this session so that each
# holds ~6 runs: U-quality's b1 moved to the label-budget lane). Session 18's store survived, so
# U-quality v3 seed 0 at medium resumes from its checkpoint.
exec bash "$(dirname "$0")/chain_rest.sh"
