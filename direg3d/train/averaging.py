"""An exponential moving average of a network's weights (Polyak averaging) during training.

The averaged copy is what a run can ship instead of the last step's weights: with batches of
64 crops the last step's weights carry that step's noise, the average carries less. Every
floating-point entry of the state dict is averaged, the batch-norm running statistics with the
weights; integer buffers (batch-norm's step counts) are copied.
"""

from __future__ import annotations

import copy

import torch


class WeightAverage:
    """``avg <- d avg + (1 - d) w`` after each optimizer step, with ``d = min(decay, (1 + n) /
    (10 + n))`` at the ``n``-th update, so that the first updates do not drag the average back to
    the initial weights for long.

    Parameters
    ----------
    net : torch.nn.Module
        The network being trained; its copy, in eval mode and without gradients, is
        :attr:`module`.
    decay : float
        In (0, 1): the average's horizon is about ``1 / (1 - decay)`` steps.
    """

    def __init__(self, net: torch.nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"WeightAverage: decay: expected a value in (0, 1), got {decay!r}")
        self.decay = float(decay)
        self.updates = 0
        self.module = copy.deepcopy(net).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        mine, theirs = self.module.state_dict(), net.state_dict()  # one key set: a deep copy
        # state-dict tensors share storage with the modules: updating them updates the average
        floats = [k for k in mine if mine[k].is_floating_point()]
        self._avg, self._src = [mine[k] for k in floats], [theirs[k] for k in floats]
        self._ints = [(mine[k], theirs[k]) for k in mine if not mine[k].is_floating_point()]

    @torch.no_grad()
    def update(self) -> float:
        """Fold the network's current weights in; returns the decay used."""
        d = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        self.updates += 1
        if self._avg:
            torch._foreach_mul_(self._avg, d)
            torch._foreach_add_(self._avg, self._src, alpha=1.0 - d)
        for a, w in self._ints:
            a.copy_(w)
        return d

    def load_state_dict(self, state: dict, updates: int) -> None:
        """Restore an average saved with a checkpoint (``resume``)."""
        self.module.load_state_dict(state)
        self.updates = int(updates)
