"""Exponential moving average of a model's weights: the weights a run validates and ships.

Small-batch training leaves the raw weights noisy from step to step; their running average
evaluates better at no cost to the optimisation, which never sees it. The decay warms up as
min(decay, (1 + n) / (10 + n)) after n updates, so early averages do not hold on to the
random initialisation.
"""
from __future__ import annotations

import torch
from torch import nn


class WeightEMA:
    """Running average of every floating-point tensor of ``model.state_dict()`` (parameters
    and batch-norm statistics); integer buffers are copied."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.updates = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Fold the model's current weights into the average."""
        weight = 1.0 - min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        for key, value in model.state_dict().items():
            if value.dtype.is_floating_point:
                self.state[key].lerp_(value.detach(), weight)
            else:
                self.state[key].copy_(value)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "weights": self.state}

    def load_state_dict(self, saved: dict) -> None:
        """Restore an average saved by state_dict (its tensors must match the model's)."""
        if saved["weights"].keys() != self.state.keys():
            raise ValueError("EMA weights do not match the model's tensors")
        self.updates = int(saved["updates"])
        self.state = {k: v.clone() for k, v in saved["weights"].items()}
