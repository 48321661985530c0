"""Style statistics of trajectories: speed, longitudinal acceleration, jerk, time headway, lane changes.

Computed from the 8 future poses at 0.5 s (so they apply equally to dataset trajectories and to
planner samples) plus the scene's current ego speed and the neighbours' futures:

- ``speed`` [m/s]: mean of the segment speeds |p_k - p_{k-1}| / 0.5 s (p_0 = origin).
- ``acc`` [m/s^2]: mean longitudinal acceleration, differences of the speed sequence
  (v_0 = current speed, then the segment speeds) over 0.5 s; ``acc_abs`` its mean magnitude.
- ``jerk`` [m/s^3]: root mean square of the differences of that acceleration sequence.
- ``headway`` [s]: median over t = 0 and the 8 future steps of the time headway to the leader,
  gap / speed, where the leader is the nearest neighbour ahead (0 < dx < 100 m) within 1.8 m
  laterally in the ego's frame at that step, and gap subtracts half of both lengths. NaN when
  no leader was seen.
- ``lane_change`` {0, 1}: the final lateral offset exceeds 2.5 m while the final heading stays
  within 0.35 rad (so a turn is not counted).

``agent_futures="constant_velocity"`` projects the neighbours from their current pose and
velocity instead of reading their recorded futures, so the statistics use nothing a planner
could not know at t = 0 (``plan_features``, the reward model's style-statistics input, does so).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from trajhf_rl.keys import SCENE

DT = 0.5
LEADER_LATERAL = 1.8
LEADER_RANGE = 100.0


def _segment_speeds(traj: torch.Tensor) -> torch.Tensor:
    xy = traj[..., :2]
    prev = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], dim=-2)
    return (xy - prev).norm(dim=-1) / DT


def constant_velocity_futures(scenes: TensorDict, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbour positions [B, N, steps, 2] at 0.5 s spacing projected from their current pose and
    velocity, with the validity mask [B, N, steps] of their current state."""
    pose, vel = scenes.get(SCENE.agents_pose)[..., :2], scenes.get(SCENE.agents_velocity)
    t = torch.arange(1, steps + 1, dtype=vel.dtype, device=vel.device) * DT
    fut = pose.unsqueeze(-2) + vel.unsqueeze(-2) * t.view(1, 1, -1, 1)
    mask = scenes.get(SCENE.agents_mask)
    return fut, mask.unsqueeze(-1).expand(*mask.shape, steps)


def style_statistics(
    scenes: TensorDict, trajectories: torch.Tensor | None = None, *, agent_futures: str = "recorded"
) -> TensorDict:
    """Per-trajectory style statistics.

    ``trajectories``: [B, L, 2|3] or [B, K, L, 2|3] in the ego frame (default: the scenes'
    ground-truth future). ``agent_futures``: ``"recorded"`` (the scenes' neighbour futures) or
    ``"constant_velocity"`` (projected from t = 0). Returns a TensorDict of [B] (or [B, K]) tensors.

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> td = empty_scenes(1)
        >>> td["future"][0, :, 0] = torch.arange(1, 9) * 10.0  # 20 m/s straight ahead
        >>> td["ego", "state"][0, 0] = 20.0
        >>> round(style_statistics(td)["speed"].item(), 3)
        20.0
    """
    traj = scenes.get(SCENE.future) if trajectories is None else trajectories
    grouped = traj.ndim == 4
    b = traj.shape[0]
    if not grouped:
        traj = traj.unsqueeze(1)
    k = traj.shape[1]
    v0 = scenes.get(SCENE.ego_state)[:, 0].view(b, 1, 1).expand(b, k, 1)
    seg = _segment_speeds(traj)  # [B, K, L]
    vseq = torch.cat([v0, seg], dim=-1)
    acc = torch.diff(vseq, dim=-1) / DT
    jerk = torch.diff(acc, dim=-1) / DT
    xy = traj[..., :2]
    if traj.shape[-1] >= 3:
        heading = traj[..., 2]
    else:
        d = torch.diff(torch.cat([torch.zeros_like(xy[..., :1, :]), xy], dim=-2), dim=-2)
        heading = torch.atan2(d[..., 1], d[..., 0])
    lane_change = ((xy[..., -1, 1].abs() > 2.5) & (heading[..., -1].abs() < 0.35)).float()
    # headway at t = 0 and the future steps
    ego_pos = torch.cat([torch.zeros_like(xy[..., :1, :]), xy], dim=-2)  # [B, K, L+1, 2]
    ego_h = torch.cat([torch.zeros_like(heading[..., :1]), heading], dim=-1)
    ego_v = vseq
    a_now = scenes.get(SCENE.agents_pose)[..., :2].unsqueeze(-2)  # [B, N, 1, 2]
    if agent_futures == "recorded":
        a_fut, a_fut_ok = scenes.get(SCENE.agents_future), scenes.get(SCENE.agents_future_mask)  # [B, N, L(, 2)]
    elif agent_futures == "constant_velocity":
        a_fut, a_fut_ok = constant_velocity_futures(scenes, xy.shape[-2])
    else:
        raise ValueError(f"agent_futures must be 'recorded' or 'constant_velocity', got {agent_futures!r}")
    a_pos = torch.cat([a_now, a_fut], dim=-2)  # [B, N, L+1, 2]
    a_ok = torch.cat([scenes.get(SCENE.agents_mask).unsqueeze(-1), a_fut_ok], dim=-1)
    a_len = scenes.get(SCENE.agents_size)[..., 0]  # [B, N]
    e_len = scenes.get(SCENE.ego_size)[:, 0]
    rel = a_pos.unsqueeze(1) - ego_pos.unsqueeze(2)  # [B, K, N, L+1, 2]
    c, s = torch.cos(ego_h).unsqueeze(2), torch.sin(ego_h).unsqueeze(2)
    dx = rel[..., 0] * c + rel[..., 1] * s
    dy = -rel[..., 0] * s + rel[..., 1] * c
    lead = a_ok.unsqueeze(1) & (dx > 0) & (dx < LEADER_RANGE) & (dy.abs() < LEADER_LATERAL)
    gap = dx - 0.5 * (a_len.view(b, 1, -1, 1) + e_len.view(b, 1, 1, 1))
    gap = torch.where(lead, gap.clamp_min(0.0), torch.full_like(gap, math.inf))
    min_gap = gap.min(dim=2).values  # [B, K, L+1]
    thw = min_gap / ego_v.clamp_min(1.0)
    thw = torch.where(torch.isfinite(thw), thw, torch.full_like(thw, math.nan))
    headway = torch.nanmedian(thw, dim=-1).values
    out = TensorDict(
        {
            "speed": seg.mean(-1),
            "acc": acc.mean(-1),
            "acc_abs": acc.abs().mean(-1),
            "jerk": jerk.pow(2).mean(-1).sqrt(),
            "headway": headway,
            "lane_change": lane_change,
        },
        batch_size=[b, k],
    )
    return out if grouped else out.squeeze(1)


def traffic_speed(scenes: TensorDict, radius: float = 50.0) -> torch.Tensor:
    """Mean speed of the valid neighbours within ``radius`` m at t = 0 (NaN when none)."""
    pose, vel, mask = scenes.get(SCENE.agents_pose), scenes.get(SCENE.agents_velocity), scenes.get(SCENE.agents_mask)
    near = mask & (pose[..., :2].norm(dim=-1) <= radius)
    sp = vel.norm(dim=-1)
    n = near.sum(-1)
    return torch.where(n > 0, (sp * near).sum(-1) / n.clamp_min(1), torch.full_like(n, float("nan"), dtype=sp.dtype))


SUMMARY_FEATURES = (
    "speed",  # mean speed / 10 m/s
    "speed_change",  # mean speed - current speed, m/s
    "acc",  # mean longitudinal acceleration, m/s^2
    "acc_abs",  # mean |acceleration|, m/s^2
    "jerk",  # RMS jerk / 3 m/s^3
    "headway",  # median time headway (neighbours at constant velocity; none or > 6 s counts as 6 s) / 3 s
    "speed_rel_traffic",  # mean speed - mean neighbour speed within 50 m (0 without neighbours) / 5 m/s
    "lateral",  # final lateral offset / 3 m
    "lane_change",  # {0, 1}
)  # then the acceleration of each 0.5 s step (from the current speed) / 2 m/s^2: L more features


def plan_feature_names(horizon: int = 8) -> tuple[str, ...]:
    """Names of the ``plan_features`` columns for trajectories of ``horizon`` waypoints."""
    return SUMMARY_FEATURES + tuple(f"acc_{k}" for k in range(1, horizon + 1))


def plan_features(scenes: TensorDict, traj: torch.Tensor, *, cap: float = 6.0) -> torch.Tensor:
    """The style statistics of trajectories as a feature vector [B, 9 + L] (``plan_feature_names(L)``,
    scaled to about unit range).

    ``traj`` [B, L, 2|3] in the ego frame; the neighbours are projected at constant
    velocity, so only what is known at t = 0 is used. The reward model's style-statistics input.

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> td = empty_scenes(1)
        >>> td["ego", "state"][0, 0] = 20.0
        >>> traj = torch.zeros(1, 8, 2)
        >>> traj[0, :, 0] = torch.arange(1, 9) * 10.0  # 20 m/s, held
        >>> f = plan_features(td, traj)
        >>> f.shape, round(f[0, 0].item(), 3), round(f[0, 1].item(), 3)
        (torch.Size([1, 17]), 2.0, 0.0)
    """
    if traj.ndim != 3 or traj.shape[-1] < 2 or traj.shape[0] != scenes.batch_size[0]:
        raise ValueError(
            f"plan_features: trajectories must be [B, L, 2|3] with B = {scenes.batch_size[0]} scenes, "
            f"got {tuple(traj.shape)}"
        )
    st = style_statistics(scenes, traj, agent_futures="constant_velocity")
    v0 = scenes.get(SCENE.ego_state)[:, 0]
    hw = st["headway"]
    hw = torch.where(torch.isfinite(hw), hw.clamp(max=cap), torch.full_like(hw, cap))
    ts = traffic_speed(scenes)
    rel = torch.where(torch.isfinite(ts), st["speed"] - ts, torch.zeros_like(st["speed"]))
    acc = torch.diff(torch.cat([v0[:, None], _segment_speeds(traj)], -1), dim=-1) / DT
    summary = torch.stack(
        [
            st["speed"] / 10.0,
            st["speed"] - v0,
            st["acc"],
            st["acc_abs"],
            st["jerk"] / 3.0,
            hw / 3.0,
            rel / 5.0,
            traj[..., -1, 1] / 3.0,
            st["lane_change"],
        ],
        -1,
    )
    return torch.cat([summary, acc / 2.0], -1)


def summarize(stats: TensorDict) -> dict:
    """Median, interquartile range, mean and count per statistic (NaNs skipped)."""
    out = {}
    for key, v in stats.items():
        v = v.flatten().float()
        v = v[torch.isfinite(v)]
        if v.numel() == 0:
            out[key] = {"n": 0}
            continue
        q = torch.quantile(v, torch.tensor([0.25, 0.5, 0.75]))
        out[key] = {
            "n": int(v.numel()),
            "mean": v.mean().item(),
            "median": q[1].item(),
            "q25": q[0].item(),
            "q75": q[2].item(),
        }
    return out
