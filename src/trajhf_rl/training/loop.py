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


class NonFiniteError(FloatingPointError):
    """A loss or gradient is NaN or infinite: the step stops before the update, so no weights (and no
    checkpoint written after) ever hold a NaN."""


def optimizer_step(
    loss: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    params: Iterable[torch.nn.Parameter],
    *,
    info: DistInfo | None = None,
    grad_clip: float | None = None,
    where: str = "",
) -> float | None:
    """zero_grad, backward, gradient all-reduce across ranks (``info``), optional norm clipping, step.
    Returns the gradient norm before clipping when ``grad_clip`` is set. A non-finite loss or gradient
    norm raises :class:`NonFiniteError` naming ``where`` (the step and batch) before any update.

    Examples:
        >>> w = torch.nn.Parameter(torch.tensor([1.0]))
        >>> opt = torch.optim.SGD([w], lr=0.1)
        >>> optimizer_step(w.sum() * float("nan"), opt, [w], where="step 3")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        trajhf_rl.training.loop.NonFiniteError: step 3: the loss is nan; no update was made (...)
    """
    params = list(params)
    here = where or "a training step"
    optimizer.zero_grad(set_to_none=True)
    if not bool(torch.isfinite(loss.detach()).all()):
        raise NonFiniteError(
            f"{here}: the loss is {loss.detach().float().sum().item()}; no update was made "
            "(look for NaN or inf in the batch's data)"
        )
    loss.backward()
    if info is not None:
        average_gradients(params, info)
    norm = torch.nn.utils.clip_grad_norm_(params, float(grad_clip) if grad_clip is not None else float("inf"))
    if not bool(torch.isfinite(norm)):
        optimizer.zero_grad(set_to_none=True)
        raise NonFiniteError(f"{here}: the gradient norm is {float(norm)}; no update was made")
    optimizer.step()
    return float(norm) if grad_clip is not None else None
