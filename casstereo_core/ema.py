"""Exponential moving average of a model's weights: the weights a run validates and ships.

Small-batch training leaves the raw weights noisy from step to step; their running average
evaluates better at no cost to the optimisation, which never sees it. From a random
initialisation the decay warms up as min(decay, (1 + n) / (10 + n)) after n updates, so early
averages do not hold on to it; from trained weights (a warm start, an older checkpoint) it
is the full decay from the first update, so the average keeps what they already know while
a fresh optimiser settles.
"""
from __future__ import annotations

import torch
from torch import nn


class WeightEMA:
    """Running average of every floating-point tensor of ``model.state_dict()`` (parameters
    and batch-norm statistics); integer buffers are copied."""

    def __init__(self, model: nn.Module, decay: float, trained: bool = False) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.updates = 0
        self.warm_up = not trained
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Fold the model's current weights into the average."""
        decay = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates)) if self.warm_up else self.decay
        weight = 1.0 - decay
        for key, value in model.state_dict().items():
            if value.dtype.is_floating_point:
                self.state[key].lerp_(value.detach(), weight)
            else:
                self.state[key].copy_(value)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "warm_up": self.warm_up, "weights": self.state}

    def load_state_dict(self, saved: dict) -> None:
        """Restore an average saved by state_dict (its tensors must match the model's)."""
        if saved["weights"].keys() != self.state.keys():
            raise ValueError("EMA weights do not match the model's tensors")
        self.updates = int(saved["updates"])
        self.warm_up = bool(saved.get("warm_up", True))
        self.state = {k: v.clone() for k, v in saved["weights"].items()}
