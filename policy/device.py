"""The one device choice: `auto` = the GPU when there is one, else the CPU; under torchrun each rank
takes the GPU of its LOCAL_RANK."""
from __future__ import annotations

import os

import torch


def select_device(spec: str = "auto", distributed: bool = False) -> torch.device:
    if spec not in ("auto", "cpu", "cuda") and not spec.startswith("cuda:"):
        raise ValueError(f"device {spec!r}: valid: auto, cpu, cuda, cuda:<index>")
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if spec == "auto" else spec)
    if device.type == "cuda" and distributed:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(device)
    return device
