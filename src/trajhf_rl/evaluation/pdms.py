"""PDMS-style closed-loop score after NAVSIM v1.1, computed from :class:`~trajhf_rl.envs.closed_loop.EpisodeLog`.

Per planning step i (replanning frame f_i) over the window of the next 4 s of the executed
episode, W_i = [f_i, f_i + 4 s] (cut at the episode's end):

- NC: 0 if the ego has an at-fault collision in W_i (being rear-ended in its lane is not at fault).
- DAC: 0 if any ego corner leaves every lane in W_i.
- EP: ego progress along the road (the x axis of highway-env's straight roads) over W_i divided
  by the larger of the reference driver's and the ego's progress over the same seconds; 1 when
  both are under 5 m. The reference is the normal IDM/MOBIL profile driving the same episode.
- TTC: 0 if in any frame of W_i the ego, projected at constant velocity 0.3/0.6/0.9 s ahead,
  overlaps an agent in front of it (projected the same way).
- C: 1 if the executed motion over W_i stays inside the comfort bounds at 10 Hz
  (:data:`COMFORT_BOUNDS`), from finite differences of the simulated speed and heading.

``PDMS_i = NC x DAC x (5 EP + 5 TTC + 2 C) / 12``; an episode scores the mean over its planning
steps and a planner the mean over episodes. Differences from NAVSIM: its score simulates each
4 s plan open-loop against logged agents, ours reads the same quantities off the closed-loop
rollout (so a collision ends the episode and zeroes NC for the steps before it within 4 s), and
progress is measured along x instead of a route's centreline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from trajhf_rl import geometry
from trajhf_rl.evaluation.stats import binomial_ci, ci95
from trajhf_rl.geometry import COMFORT_BOUNDS

WINDOW_S = 4.0
EP_MIN_PROGRESS = 5.0  # m


def motion_signals(ego: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Kinematic signals [F] of an ego track [F, >=4] (x, y, heading, speed) by finite differences
    (numpy; :func:`trajhf_rl.geometry.motion_signals`, the plan-level comfort term uses the same).

    Examples:
        >>> f = np.arange(20) * 0.1
        >>> ego = np.stack([10 * f, 0 * f, 0 * f, 10 + 1.0 * f], 1)  # 1 m/s^2, straight
        >>> round(float(motion_signals(ego, 0.1)["lon_acc"][5]), 6)
        1.0
    """
    e = torch.from_numpy(np.asarray(ego, float))
    return {k: v.numpy() for k, v in geometry.motion_signals(e[:, 2], e[:, 3], dt).items()}


def comfortable(sig: dict[str, np.ndarray], bounds: dict = COMFORT_BOUNDS) -> bool:
    """Whether every signal stays inside its comfort bound (:func:`trajhf_rl.geometry.comfortable`)."""
    return bool(geometry.comfortable({k: torch.as_tensor(np.asarray(v)) for k, v in sig.items()}, bounds))


def ego_progress(x_ego_delta: float, x_ref_delta: float, min_progress: float = EP_MIN_PROGRESS) -> float:
    """NAVSIM's EP: ego progress / max(reference, ego); 1 when both are under ``min_progress`` m.

    Examples:
        >>> ego_progress(50.0, 100.0), ego_progress(120.0, 100.0), ego_progress(2.0, 4.0)
        (0.5, 1.0, 1.0)
    """
    e, r = max(float(x_ego_delta), 0.0), max(float(x_ref_delta), 0.0)
    if max(e, r) < min_progress:
        return 1.0
    return float(np.clip(e / max(e, r), 0.0, 1.0))


def pdms_combine(nc, dac, ep, ttc, c):
    """``NC x DAC x (5 EP + 5 TTC + 2 C) / 12`` (elementwise).

    Examples:
        >>> pdms_combine(1, 1, 1, 1, 1), pdms_combine(1, 1, 0.5, 1, 0), pdms_combine(0, 1, 1, 1, 1)
        (1.0, 0.625, 0.0)
    """
    return nc * dac * (5 * ep + 5 * ttc + 2 * c) / 12.0


@dataclass
class StepScores:
    """Sub-scores per planning step of one episode ([S] arrays)."""

    nc: np.ndarray
    dac: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    c: np.ndarray

    @property
    def pdms(self) -> np.ndarray:
        return pdms_combine(self.nc, self.dac, self.ep, self.ttc, self.c)


def score_episode(log, window_s: float = WINDOW_S) -> StepScores:
    """The sub-scores of every planning step of an :class:`EpisodeLog`."""
    w = int(round(window_s / log.dt))
    last = log.num_frames - 1
    rows = []
    for f in log.plan_frames:
        e = min(f + w, last)
        sl = slice(f, e + 1)
        nc = 0.0 if log.collision[f + 1 : e + 1].any() else 1.0
        dac = 0.0 if log.offroad[sl].any() else 1.0
        ep = ego_progress(log.ego[e, 0] - log.ego[f, 0], log.reference_x[e] - log.reference_x[f])
        ttc = 0.0 if log.ttc_violation[sl].any() else 1.0
        c = 1.0 if comfortable(motion_signals(log.ego[sl], log.dt)) else 0.0
        rows.append((nc, dac, ep, ttc, c))
    a = np.asarray(rows, float).reshape(-1, 5)
    return StepScores(*(a[:, i] for i in range(5)))


def summarize(logs: list, window_s: float = WINDOW_S) -> dict:
    """Closed-loop figures of a planner over its episodes.

    PDMS and sub-scores: mean over episodes of the per-episode mean over planning steps. ``collision_rate``:
    share of episodes with an at-fault collision (``collision_rate_any``: any collision), ``offroad_rate``
    likewise, each with its count and 95 % Wilson interval (``collision_rate_ci95`` = [low, high]); sub-score
    intervals (``pdms_ci95``) are Student-t half-widths; ``mean_speed``: m/s over the planner-driven frames;
    ``headway``: time headway to the leader in the lane (s), over planner-driven frames that have one within 100
    m.
    """
    per = {k: [] for k in ("pdms", "nc", "dac", "ep", "ttc", "c")}
    speeds, headways, coll, coll_any, offroad = [], [], [], [], []
    for log in logs:
        s = score_episode(log, window_s)
        if len(s.nc) == 0:
            continue
        for k in ("nc", "dac", "ep", "ttc", "c"):
            per[k].append(float(getattr(s, k).mean()))
        per["pdms"].append(float(s.pdms.mean()))
        drive = slice(log.start_frame, None)
        speeds.append(log.ego[drive, 3])
        hw = log.headway[drive]
        headways.append(hw[np.isfinite(hw)])
        coll.append(bool(log.collision.any()))
        coll_any.append(bool(log.collision_any.any()))
        offroad.append(bool(log.offroad[drive].any()))
    if not per["pdms"]:
        raise ValueError("no scored planning steps: every episode ended before its first plan")
    sp = np.concatenate(speeds)
    hw = np.concatenate(headways) if headways else np.zeros(0)
    out = {f"{k}": float(np.mean(v)) for k, v in per.items()}
    out.update({f"{k}_ci95": _ci(per[k]) for k in per})
    q = np.percentile(hw, [25, 50, 75]) if len(hw) else [float("nan")] * 3
    out.update(
        {
            "episodes": len(per["pdms"]),
            "collisions": int(np.sum(coll)),
            "collision_rate": float(np.mean(coll)),
            "collision_rate_ci95": list(binomial_ci(int(np.sum(coll)), len(coll))),
            "collision_rate_any": float(np.mean(coll_any)),
            "offroads": int(np.sum(offroad)),
            "offroad_rate": float(np.mean(offroad)),
            "offroad_rate_ci95": list(binomial_ci(int(np.sum(offroad)), len(offroad))),
            "mean_speed": float(sp.mean()),
            "headway_median": float(q[1]),
            "headway_q25": float(q[0]),
            "headway_q75": float(q[2]),
            "headway_share_under_1s": float((hw < 1.0).mean()) if len(hw) else float("nan"),
        }
    )
    return out


def _ci(values: list[float]) -> float:
    """Half-width of the Student-t 95 % interval of the mean (NaN for fewer than two values)."""
    return ci95(values)[1]
