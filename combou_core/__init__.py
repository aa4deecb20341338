"""combou_core: COMBO and its unlabeled-data variants. Imports torch, numpy and gymnasium only."""

__version__ = "0.1.0"
