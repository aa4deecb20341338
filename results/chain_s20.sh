#!/usr/bin/env bash
# Session 20's order: chain_rest.sh unchanged. Session 19's store survived, so U-quality v3 seed 1 at
# medium (epoch 30) and label-budget v3 seed 1 at 100k (epoch 12) resume from their checkpoints.
exec bash "$(dirname "$0")/chain_rest.sh"
