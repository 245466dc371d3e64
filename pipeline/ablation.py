"""`make ablation SUITE=object [LAYERS=even4,last4,all] [DTYPE=int8]`: the paper's layer ablation,
the `layers` plan of pipeline/experiment.py (features, training and evaluation per preset, the disk
checked first, then the report with the ablation table)."""
from .experiment import ablation_main as main

__all__ = ["main"]
