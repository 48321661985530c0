"""Open-loop evaluation of planners and baselines on a dataset split.

Metrics per scene, then averaged: minADE/meanADE/minFDE/meanFDE over K samples, Diversity
(DiffusionDrive footprint form), and ADE/FDE of the single selected plan (EM for the diffusion
planner, the prediction itself for the regression head, straight-line extrapolation for the
constant-velocity baseline).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from trajhf_rl.evaluation.metrics import displacement_metrics, diversity
from trajhf_rl.keys import SCENE


def constant_velocity(scenes: TensorDict, dt: float = 0.5, horizon: int = 8) -> torch.Tensor:
    """Constant-velocity extrapolation along the current heading: plans [B, L, 3]."""
    v = scenes.get(SCENE.ego_state)[:, 0]
    t = torch.arange(1, horizon + 1, dtype=v.dtype) * dt
    x = v[:, None] * t[None]
    return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)


def _mean(rows: list[TensorDict]) -> dict:
    td = torch.cat(rows)
    return {k: td.get(k).float().mean().item() for k in td.keys()}


def evaluate_planner(
    planner,
    batches: Iterable[TensorDict],
    *,
    k: int = 8,
    seed: int = 0,
    with_diversity: bool = True,
    progress: bool = False,
    max_scenes: int | None = None,
    outputs: list[TensorDict] | None = None,
) -> dict:
    """Average metrics of a planner (diffusion or regression) over scene batches.

    ``outputs``: a list that receives each batch's planner output (``samples``, ``plan``), so a
    caller that also needs the plans (judges, rewards, plots) does not sample them again.
    """
    device = next(planner.parameters()).device
    g = torch.Generator(device=device).manual_seed(seed)
    rows: list[TensorDict] = []
    n = 0
    planner.eval()
    for batch in tqdm(batches, desc="eval", disable=not progress):
        if max_scenes is not None and n >= max_scenes:
            break
        if max_scenes is not None:
            batch = batch[: max_scenes - n]
        n += batch.batch_size[0]
        batch = batch.to(device)
        gt = batch.get(SCENE.future)
        kind = getattr(planner.config, "head", "diffusion")
        if kind == "diffusion":
            out = planner.plan(batch, k, generator=g)
            m = displacement_metrics(out.get("samples"), gt)
            sel = displacement_metrics(out.get("plan").unsqueeze(1), gt)
            m.set("em_ade", sel.get("mean_ade"))
            m.set("em_fde", sel.get("mean_fde"))
            if with_diversity:
                m.set("diversity", diversity(out.get("samples")))
        else:
            out = planner.plan(batch)
            sel = displacement_metrics(out.get("plan").unsqueeze(1), gt)
            m = TensorDict({"ade": sel.get("mean_ade"), "fde": sel.get("mean_fde")}, batch_size=sel.batch_size)
        rows.append(m.cpu())
        if outputs is not None:
            outputs.append(out.select("samples", "plan").cpu())
    return {"scenes": n, **_mean(rows)}


def evaluate_constant_velocity(batches: Iterable[TensorDict], max_scenes: int | None = None) -> dict:
    rows, n = [], 0
    for batch in batches:
        if max_scenes is not None and n >= max_scenes:
            break
        if max_scenes is not None:
            batch = batch[: max_scenes - n]
        n += batch.batch_size[0]
        sel = displacement_metrics(constant_velocity(batch).unsqueeze(1), batch.get(SCENE.future))
        rows.append(TensorDict({"ade": sel.get("mean_ade"), "fde": sel.get("mean_fde")}, batch_size=sel.batch_size))
    return {"scenes": n, **_mean(rows)}
