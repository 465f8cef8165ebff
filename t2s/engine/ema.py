"""Weight averaging: an exponential moving average (EMA) of a model's weights.

``train.ema_decay = d`` (0 = off) keeps a copy of the model whose every floating-point entry
of the state dict (parameters and buffers such as batch-norm statistics) follows, after each
optimisation step ``n`` (1-based),

    ema = d_n * ema + (1 - d_n) * weights,     d_n = min(d, (1 + n) / (10 + n))

and whose integer entries (batch-norm step counters) are copied.  The warm-up of ``d_n`` keeps
the initial weights from dominating a short run (with d = 0.999 a plain EMA still holds 14 %
of them after 2000 steps).  Evaluation and the checkpoint's ``model`` entry use the averaged
weights; the checkpoint also holds the optimiser's own weights (``train_model``) and
``ema`` = ``{"decay", "updates"}``, so a resumed run continues both exactly.
"""
from __future__ import annotations

import copy

import torch


def ema_factor(decay: float, updates: int) -> float:
    """d_n of the module docstring: the weight of the old average at update ``updates``."""
    return min(float(decay), (1.0 + updates) / (10.0 + updates))


class ModelEMA:
    """The averaged copy (:attr:`model`, eval mode, no gradients) of a model."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < float(decay) < 1.0:
            raise ValueError(f"train.ema_decay must be in (0, 1) for an average, got {decay}")
        self.decay, self.updates = float(decay), 0
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """One step of the average towards ``model``'s current weights."""
        self.updates += 1
        d = ema_factor(self.decay, self.updates)
        theirs = model.state_dict()
        for name, mine in self.model.state_dict().items():
            new = theirs[name].detach()
            if mine.is_floating_point():
                mine.mul_(d).add_(new.to(mine.dtype), alpha=1.0 - d)
            else:
                mine.copy_(new)

    def state(self) -> dict:
        """``{"decay", "updates"}`` for the checkpoint (the weights go in its ``model``)."""
        return {"decay": self.decay, "updates": int(self.updates)}

    def load(self, weights: dict, state: dict) -> None:
        """The averaged ``weights`` (a state dict) and the ``state`` of :meth:`state`."""
        self.model.load_state_dict(weights, strict=True)
        self.updates = int(state.get("updates", 0))
