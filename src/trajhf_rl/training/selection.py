"""Checkpoint selection on validation splits: the best style figure among the weights that keep normal driving.

During RL the finetune recipe scores the policy every ``select.every`` iterations on two validation
splits: the style split (scenes with a normal history and the target style's future; lower ``metric``
is better, the EM plan's ADE by default) and normal driving (normal history, normal future; minADE).
:class:`CheckpointSelector` keeps a copy of the weights with the best style figure among the checks
whose normal minADE stays within ``max_ratio`` of the pretrained planner's (iteration 0). The
pretrained weights themselves are the first candidate, so a run whose every check breaks the normal
bound exports the pretrained planner and says so (``selected_iteration`` 0). Model selection on
validation data only; the test splits are scored after it (docs/dpgrpo.md, "Checkpoint selection").

Examples:
    >>> import torch
    >>> m = torch.nn.Linear(2, 1)
    >>> sel = CheckpointSelector(max_ratio=1.3)
    >>> sel.consider(0, style=4.0, normal=0.10, module=m)    # the reference sets the bound 0.13
    True
    >>> _ = torch.nn.init.zeros_(m.weight)
    >>> sel.consider(10, style=3.0, normal=0.12, module=m)   # better style, normal within bound
    True
    >>> sel.consider(20, style=2.0, normal=0.20, module=m)   # better style, normal broken: skipped
    False
    >>> sel.best_iteration, sel.best_style
    (10, 3.0)
    >>> _ = torch.nn.init.ones_(m.weight); sel.restore(m); float(m.weight.abs().sum())
    0.0
"""

from __future__ import annotations

import math

import torch
from torch import nn


class CheckpointSelector:
    """Keep the weights with the lowest style figure whose normal figure is within ``max_ratio`` of the first's.

    Args:
        max_ratio: the normal-driving bound as a multiple of the first check's normal figure (the
            pretrained planner's); must be at least 1.
    """

    def __init__(self, max_ratio: float = 1.3) -> None:
        if not (isinstance(max_ratio, (int, float)) and math.isfinite(max_ratio) and max_ratio >= 1.0):
            raise ValueError(f"select.max_ratio must be a finite number >= 1, got {max_ratio!r}")
        self.max_ratio = float(max_ratio)
        self.reference_normal: float | None = None
        self.best_iteration: int | None = None
        self.best_style = math.inf
        self.best_state: dict[str, torch.Tensor] | None = None
        self.history: list[dict] = []

    @property
    def bound(self) -> float | None:
        """The largest normal figure a candidate may have (None before the first check)."""
        return None if self.reference_normal is None else self.max_ratio * self.reference_normal

    def consider(
        self, iteration: int, *, style: float, normal: float, module: nn.Module, extra: dict | None = None
    ) -> bool:
        """Record one check; keep ``module``'s weights if they are the new best. Returns whether they were.
        ``extra``: figures recorded with the check but never used to select (e.g. the test split's)."""
        if not (math.isfinite(style) and math.isfinite(normal)):
            raise ValueError(f"iteration {iteration}: non-finite validation figures style={style}, normal={normal}")
        if self.reference_normal is None:
            self.reference_normal = float(normal)
        ok = normal <= self.bound + 1e-12
        better = ok and style < self.best_style
        if better:
            self.best_iteration, self.best_style = int(iteration), float(style)
            self.best_state = {k: v.detach().to("cpu", copy=True) for k, v in module.state_dict().items()}
        check = {"iteration": int(iteration), "style": float(style), "normal": float(normal)}
        self.history.append({**check, "eligible": ok, "kept": better, **(extra or {})})
        return better

    def restore(self, module: nn.Module) -> None:
        """Load the kept weights into ``module``."""
        if self.best_state is None:
            raise RuntimeError("no check recorded: call consider() first")
        module.load_state_dict(self.best_state)

    def state_dict(self) -> dict:
        return {
            "max_ratio": self.max_ratio,
            "reference_normal": self.reference_normal,
            "best_iteration": self.best_iteration,
            "best_style": self.best_style,
            "best_state": self.best_state,
            "history": list(self.history),
        }

    def load_state_dict(self, state: dict) -> None:
        self.max_ratio = float(state["max_ratio"])
        self.reference_normal = state["reference_normal"]
        self.best_iteration = state["best_iteration"]
        self.best_style = float(state["best_style"])
        self.best_state = state["best_state"]
        self.history = list(state["history"])

    def summary(self) -> dict:
        """What the run's summary.json records: the bound, the selected iteration and every check."""
        return {
            "max_ratio": self.max_ratio,
            "normal_bound": self.bound,
            "selected_iteration": self.best_iteration,
            "selected_style": None if self.best_iteration is None else self.best_style,
            "checks": list(self.history),
        }
