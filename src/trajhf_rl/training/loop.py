"""The one optimisation step every recipe takes (pretraining, reward model, SL/DPO, RL, refresh).

Examples:
    >>> import torch
    >>> w = torch.nn.Parameter(torch.tensor([1.0]))
    >>> opt = torch.optim.SGD([w], lr=0.5)
    >>> optimizer_step(total_loss({"loss_a": (w**2).sum(), "kl": torch.tensor(9.0)}), opt, [w])
    >>> w.item()  # 1 - 0.5 * 2
    0.0
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

from trajhf_rl.objectives.factory import total_loss  # noqa: F401  (the loss a step minimises)
from trajhf_rl.training.distributed import DistInfo, average_gradients


def optimizer_step(
    loss: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    params: Iterable[torch.nn.Parameter],
    *,
    info: DistInfo | None = None,
    grad_clip: float | None = None,
) -> float | None:
    """zero_grad, backward, gradient all-reduce across ranks (``info``), optional norm clipping, step.
    Returns the gradient norm before clipping when ``grad_clip`` is set."""
    params = list(params)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if info is not None:
        average_gradients(params, info)
    gnorm = None
    if grad_clip is not None:
        gnorm = float(torch.nn.utils.clip_grad_norm_(params, float(grad_clip)))
    optimizer.step()
    return gnorm
