"""`make pretrain-data`: the multi-view sets of `make pretrain-backbone` alone (pipeline/pretrain.py)."""
from .pretrain import main_data as main

__all__ = ["main"]
