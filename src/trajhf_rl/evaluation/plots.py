"""Plots for people to look at: BEV scenes with ground truth, samples and a chosen plan."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt  # the backend is the user's (matplotlib picks Agg where there is no display)
import numpy as np
import torch
from tensordict import TensorDict

from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.keys import SCENE  # noqa: E402


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Lay out, write (creating the folder) and close a figure; its path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_scene(
    ax,
    scene: TensorDict,
    schema: SceneSchema | None = None,
    *,
    samples: torch.Tensor | None = None,
    plan: torch.Tensor | None = None,
    title: str = "",
) -> None:
    """Draw one scene (unbatched TensorDict) on ``ax``: raster, lanes, agents, history, future.

    ``samples`` [K, L, >=2] are drawn thin, ``plan`` [L, >=2] bold. Axes: x forward (up), y left.
    """
    schema = schema or SceneSchema()
    x_min, x_max, y_min, y_max = schema.raster.extent
    bev = scene.get(SCENE.bev).float().numpy() / 255.0
    img = np.ones((*bev.shape[1:], 3))
    img[bev[0] > 0] = (0.85, 0.85, 0.85)
    img[bev[1] > 0] = (0.65, 0.65, 0.75)
    img[bev[2] > 0] = (0.95, 0.6, 0.4)
    img[bev[4] > 0] = (0.3, 0.5, 0.9)
    # row 0 = farthest ahead (x_max), col 0 = leftmost (y_max); plot y to the left as -y on the horizontal axis
    ax.imshow(img, extent=(-y_max, -y_min, x_min, x_max), origin="upper", interpolation="nearest")
    lanes, lmask = scene.get(SCENE.lanes).numpy(), scene.get(SCENE.lanes_mask).numpy()
    for p in range(lanes.shape[0]):
        if lmask[p].any():
            ax.plot(-lanes[p, lmask[p], 1], lanes[p, lmask[p], 0], color="0.5", lw=0.5, ls="--")
    hist, hm = scene.get(SCENE.ego_history).numpy(), scene.get(SCENE.ego_history_mask).numpy()
    ax.plot(-hist[hm, 1], hist[hm, 0], "o-", color="tab:blue", ms=2, lw=1, label="history")
    if samples is not None:
        s = samples.detach().cpu().numpy()
        for k in range(s.shape[0]):
            ax.plot(
                -s[k, :, 1], s[k, :, 0], "-", color="tab:purple", alpha=0.5, lw=0.8, label="samples" if k == 0 else None
            )
    fut = scene.get(SCENE.future).numpy()
    ax.plot(-fut[:, 1], fut[:, 0], "o-", color="tab:green", ms=2.5, lw=1.5, label="ground truth")
    if plan is not None:
        pl = plan.detach().cpu().numpy()
        ax.plot(-pl[:, 1], pl[:, 0], "s-", color="tab:red", ms=2.5, lw=1.8, label="plan")
    ax.set_xlim(-y_max, -y_min)
    ax.set_ylim(x_min, x_max)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_title(title, fontsize=7)


def save_scene_grid(
    scenes: TensorDict,
    path: str | Path,
    schema: SceneSchema | None = None,
    *,
    samples: torch.Tensor | None = None,
    plans: torch.Tensor | None = None,
    titles: list[str] | None = None,
    cols: int = 6,
) -> Path:
    """Save a PNG grid of scenes [B] (optionally with samples [B, K, L, D] and plans [B, L, D])."""
    b = scenes.batch_size[0]
    rows = int(np.ceil(b / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols, 4.0 * rows), squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= b:
            ax.axis("off")
            continue
        plot_scene(
            ax,
            scenes[i],
            schema,
            samples=None if samples is None else samples[i],
            plan=None if plans is None else plans[i],
            title=titles[i] if titles else f"scene {int(scenes[i].get(SCENE.scene_id))}",
        )
    axes.flat[0].legend(fontsize=5, loc="lower left")
    return save_figure(fig, path, dpi=140)


LEARNING_CURVES = (
    ("train/reward_mean", "mean reward"),
    ("train/kl_ref", "KL to the reference (per step)"),
    ("train/loss_objective", "policy loss (loss_objective)"),
    ("train/loss_kl", "regulariser (loss_kl)"),
    ("train/loss_bc", "regulariser (loss_bc)"),
    ("train/loss_fkl", "regulariser (loss_fkl)"),
    ("train/loss_critic", "critic loss"),
    ("train/reward_group_std", "within-group reward std"),
)


def read_scalar_logs(log_dir: str | Path) -> dict[str, tuple[list[int], list[float]]]:
    """The scalars a TorchRL CSV logger wrote under ``log_dir`` (``scalars/<a>/<b>.csv`` holding
    ``step,value`` rows) as ``{"a/b": (steps, values)}``; the latest value of a step logged twice (a
    resumed run) counts."""
    root = Path(log_dir)
    out: dict[str, tuple[list[int], list[float]]] = {}
    for f in sorted(root.rglob("scalars/**/*.csv")):
        rows: dict[int, float] = {}
        for line in f.read_text().splitlines():
            parts = line.split(",")
            if len(parts) >= 2:
                try:
                    rows[int(float(parts[0]))] = float(parts[1])
                except ValueError:
                    continue
        key = str(f.relative_to(next(p for p in f.parents if p.name == "scalars")).with_suffix(""))
        steps = sorted(rows)
        out[key] = (steps, [rows[s] for s in steps])
    return out


def save_learning_curves(log_dir: str | Path, path: str | Path, curves=LEARNING_CURVES) -> Path | None:
    """A PNG of the finetuning's learning curves (reward, KL to the reference, losses) from its CSV
    logs, one panel per logged curve; None when none of ``curves`` was logged (e.g. another logger)."""
    logs = read_scalar_logs(log_dir)
    found = [(k, title) for k, title in curves if k in logs and logs[k][0]]
    if not found:
        return None
    cols = min(3, len(found))
    rows = (len(found) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), squeeze=False)
    for ax, (key, title) in zip(axes.flat, found, strict=False):
        steps, values = logs[key]
        ax.plot(steps, values, lw=1.2)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("iteration", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(found) :]:
        ax.axis("off")
    return save_figure(fig, path)
