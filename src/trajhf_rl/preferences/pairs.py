"""Semi-synthetic preference pairs D_R = {(scene, x_c, x_i)} (docs/method.md section 5).

For each preference scene, q = 3 trajectories x_raw are drawn from the pretrained planner and
passed through the trajectory reconstruction autoencoder: x_i = f_eta(x_raw). The human
(style) trajectory x_c is preferred to each x_i.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from trajhf_rl.diffusion.actions import with_heading
from trajhf_rl.keys import PREF, SCENE
from trajhf_rl.modules.autoencoder import TrajectoryAutoencoder, autoencoder_loss


@torch.no_grad()
def planner_samples(planner, scenes: TensorDict, q: int = 3, *, seed: int = 0, batch_size: int = 64) -> torch.Tensor:
    """x_raw: q planner samples per scene, [N, q, L, 3] metres (on the CPU, sampled on the planner's device)."""
    dev = next(planner.parameters()).device
    g = torch.Generator(device=dev).manual_seed(seed)
    out = [
        planner.sample(scenes[i : i + batch_size].to(dev), q, generator=g, check=False).get("samples").cpu()
        for i in range(0, scenes.batch_size[0], batch_size)
    ]
    return torch.cat(out)


def train_autoencoder(
    x_raw: torch.Tensor,
    x_c: torch.Tensor,
    *,
    epochs: int = 100,
    lr: float = 1e-3,
    batch_size: int = 32,
    delta: float = 0.3,
    smooth_weight: float = 0.0,
    seed: int = 0,
    progress: bool = False,
) -> tuple[TrajectoryAutoencoder, list[float]]:
    """Fit f_eta on (x_raw [N, L, >=2], x_c [N, L, >=2]) pairs; return the model and the loss per epoch."""
    torch.manual_seed(seed)
    ae = TrajectoryAutoencoder()
    opt = torch.optim.Adam(ae.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    n = x_raw.shape[0]
    history = []
    for _ in tqdm(range(epochs), desc="autoencoder", disable=not progress):
        perm = torch.randperm(n, generator=g)
        total = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i : i + batch_size]
            loss = autoencoder_loss(
                ae(x_raw[idx, :, :2]), x_raw[idx, :, :2], x_c[idx, :, :2], delta, smooth_weight
            ).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        history.append(total / max(n, 1))
    return ae, history


@torch.no_grad()
def build_pairs(scenes: TensorDict, x_raw: torch.Tensor, ae: TrajectoryAutoencoder | None) -> TensorDict:
    """One row per (scene, sample): scene keys + ``pref.chosen`` (x_c), ``pref.raw``, ``pref.rejected`` (x_i)."""
    n, q = x_raw.shape[:2]
    rows = scenes[torch.arange(n).repeat_interleave(q)].clone()
    raw = x_raw.reshape(n * q, *x_raw.shape[2:])
    rej = with_heading(ae(raw[..., :2])) if ae is not None else raw
    rows.set(PREF.chosen, rows.get(SCENE.future).clone())
    rows.set(PREF.raw, raw)
    rows.set(PREF.rejected, rej)
    return rows
