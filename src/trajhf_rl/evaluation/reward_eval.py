"""Evaluating reward models: pairwise accuracy, calibration, the reward-hacking tell classifier.

The *tell classifier* asks whether generated trajectories can be told from human ones by their
velocity statistics alone (mean and std of speed and of the longitudinal and lateral velocity;
``velocity_features``), a logistic regression trained on one split and tested on another; a
second feature set adds acceleration and jerk statistics (``motion_features``). If it can,
a reward model could learn that tell instead of the style; the reconstruction autoencoder is
meant to bring its accuracy toward chance (0.5).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from trajhf_rl.keys import PREF
from trajhf_rl.modules.autoencoder import velocities


@torch.no_grad()
def pair_rewards(
    model, pairs: TensorDict, batch_size: int = 128, rejected_key=PREF.rejected
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewards of chosen and rejected trajectories, [N] each (``rejected_key=PREF.raw``: the planner
    samples before the autoencoder)."""
    model.eval()
    rc, ri = [], []
    for i in range(0, pairs.batch_size[0], batch_size):
        b = pairs[i : i + batch_size]
        cond = model.encoder(b)
        rc.append(model(b, b.get(PREF.chosen), cond))
        ri.append(model(b, b.get(rejected_key), cond))
    return torch.cat(rc), torch.cat(ri)


def pairwise_accuracy(model, pairs: TensorDict, rejected_key=PREF.rejected) -> float:
    """Share of pairs where the chosen trajectory gets the higher reward. ``rejected_key=PREF.raw``
    compares with the raw planner samples instead of the autoencoded ones: what the reward model
    scores during RL, so a model that learned only the autoencoder's tells fails there."""
    rc, ri = pair_rewards(model, pairs, rejected_key=rejected_key)
    return float((rc > ri).float().mean())


def calibration(model, pairs: TensorDict, bins: int = 10) -> dict:
    """Predicted P(chosen > rejected) = sigmoid(r_c - r_i) against the observed rate, per bin.

    Pairs are presented in both orders (so the observed rate spans 0..1): for the reversed order
    the prediction is 1 - p and the outcome 0.
    """
    rc, ri = pair_rewards(model, pairs)
    p = torch.sigmoid(rc - ri)
    pred = torch.cat([p, 1 - p])
    y = torch.cat([torch.ones_like(p), torch.zeros_like(p)])
    edges = torch.linspace(0, 1, bins + 1)
    out = {"bin_centre": [], "predicted": [], "observed": [], "count": []}
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (pred >= lo) & ((pred < hi) | (hi == 1.0))
        if m.any():
            out["bin_centre"].append(float((lo + hi) / 2))
            out["predicted"].append(float(pred[m].mean()))
            out["observed"].append(float(y[m].mean()))
            out["count"].append(int(m.sum()))
    ece = sum(c * abs(a - b) for a, b, c in zip(out["predicted"], out["observed"], out["count"], strict=True))
    out["ece"] = ece / max(sum(out["count"]), 1)
    return out


def save_calibration_plot(cal: dict, path: str | Path, title: str = "") -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3.6, 3.4))
    ax.plot([0, 1], [0, 1], "--", color="0.6", lw=1)
    ax.plot(cal["predicted"], cal["observed"], "o-", color="tab:blue")
    ax.set_xlabel("predicted P(chosen preferred)")
    ax.set_ylabel("observed rate")
    ax.set_title(f"{title} (ECE {cal['ece']:.3f})", fontsize=8)
    from trajhf_rl.evaluation.plots import save_figure

    return save_figure(fig, path, dpi=130)


def velocity_features(traj: torch.Tensor, v0: torch.Tensor | None = None) -> torch.Tensor:
    """Velocity statistics, the tell the autoencoder targets: [N, L, >=2] -> [N, 6]
    (mean and std of speed, of the longitudinal and of the lateral velocity)."""
    v = velocities(traj[..., :2])
    sp = v.norm(dim=-1)
    return torch.stack(
        [sp.mean(-1), sp.std(-1), v[..., 0].mean(-1), v[..., 0].std(-1), v[..., 1].mean(-1), v[..., 1].std(-1)], -1
    )


def motion_features(traj: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
    """Velocity statistics plus acceleration and jerk statistics (from the current speed ``v0``): [N, 9]."""
    speed = velocities(traj[..., :2]).norm(dim=-1)
    acc = torch.diff(torch.cat([v0[:, None], speed], -1), dim=-1) / 0.5
    jerk = torch.diff(acc, dim=-1) / 0.5
    extra = torch.stack([acc.mean(-1), acc.std(-1), jerk.pow(2).mean(-1).sqrt()], -1)
    return torch.cat([velocity_features(traj), extra], -1)


def tell_classifier_accuracy(
    human_train: torch.Tensor,
    gen_train: torch.Tensor,
    human_test: torch.Tensor,
    gen_test: torch.Tensor,
    *,
    steps: int = 500,
    lr: float = 0.05,
    seed: int = 0,
) -> float:
    """Test accuracy of a logistic regression telling generated (1) from human (0) feature rows."""
    torch.manual_seed(seed)
    x = torch.cat([human_train, gen_train]).detach()
    y = torch.cat([torch.zeros(len(human_train)), torch.ones(len(gen_train))])
    mu, sd = x.mean(0), x.std(0).clamp_min(1e-6)
    w = torch.zeros(x.shape[1], requires_grad=True)
    b = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([w, b], lr=lr)
    xs = ((x - mu) / sd).detach()
    y = y.detach()
    with torch.enable_grad():
        for _ in range(steps):
            loss = torch.nn.functional.binary_cross_entropy_with_logits(xs @ w + b, y)
            opt.zero_grad()
            loss.backward()
            opt.step()
    xt = (torch.cat([human_test, gen_test]) - mu) / sd
    yt = torch.cat([torch.zeros(len(human_test)), torch.ones(len(gen_test))])
    with torch.no_grad():
        return float((((xt @ w + b) > 0).float() == yt).float().mean())
