"""Mining the preference scenes D_p = {(scene, x_c)} of a style, from both sources.

Every builder returns the kept scenes and a count of what each rule kept or dropped, so the
dataset card says why the set is what it is.

**highway-env** (needs scenes generated with ``--counterfactual normal``: the same situation
driven by the normal profile). A scene is a *preference scenario* for ``aggressive`` when the
styled ego's future differs from the normal counterfactual by one of:

- ``lane_change``: the style changes lane where the normal profile does not (aggressive), or
  keeps its lane where the normal profile changes (defensive);
- ``speed``: mean speed differs by at least ``min_speed_diff`` (1.0 m/s) in the style's direction
  (faster for aggressive, slower for defensive);
- ``headway``: time headway differs by at least ``min_headway_diff`` (0.5 s) in the style's
  direction (shorter for aggressive, longer for defensive);

and the two futures are at least ``min_ade`` (1.0 m) apart on average.

**NGSIM** (real driving, no counterfactual): percentile rules on the smoothed style statistics
of the scenes with the ego moving (> 2 m/s), percentiles taken over the whole input set:

- aggressive: headway < P25 (``short_headway``), or speed relative to the surrounding traffic
  > P75 (``fast_for_traffic``), or mean |acceleration| > P75 and RMS jerk > P75
  (``harsh_acceleration``), or a lane change into a gap < P25 of the accepted gaps
  (``tight_lane_change``);
- defensive: headway > P75 (``long_headway``), or speed relative to traffic < P25
  (``slow_for_traffic``), provided no lane change into a gap below the median.

(Strict inequalities, so a degenerate statistic, e.g. all zeros, selects nothing.)

**Key frames** ("when the defining change begins, not before, not after it is under way"):

- highway: the divergence from the counterfactual (first waypoint more than 0.5 m apart) must
  start within ``onset_s`` (1.5 s; else ``too_early``), and the change must not be under way at
  t = 0 (``under_way``: for a lane change, the ego already moved more than 0.5 m laterally in the
  last second of history; for speed, |acceleration| at t = 0 already exceeds 1.0 m/s^2 in the
  style's direction);
- NGSIM: consecutive qualifying scenes of one recorded car (0.5 s apart) form a run; only the
  first scene of a run is kept, the rest are ``under_way``.

**Model rejection**: scenes whose x_c the pretrained planner already covers (minADE@K below
``reject_below`` metres, default 0.3) are dropped (``covered_by_planner``).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import torch
from tensordict import TensorDict

from trajhf_rl.data.style_stats import style_statistics, traffic_speed
from trajhf_rl.evaluation.metrics import displacement_metrics
from trajhf_rl.keys import PREF, SCENE

STYLES = ("aggressive", "defensive")


class MissingCounterfactualError(KeyError, ValueError):
    """Highway mining needs the ``pref.counterfactual_future`` key: a missing key, and bad input."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _check_style(style: str) -> float:
    """+1 for styles that drive faster / closer than normal (aggressive), -1 for the reverse.

    A user style (a profile in ``envs/styles``) gets the direction of its desired speed against
    the normal profile's (then of its time headway, reversed).
    """
    if style in STYLES:
        return 1.0 if style == "aggressive" else -1.0
    from trajhf_rl.data.profiles import ProfileError, StyleProfile

    try:
        prof, normal = StyleProfile.load(style), StyleProfile.load("normal")
    except ProfileError as e:
        raise ValueError(f"preference mining knows {STYLES} and the profiles in envs/styles; {e}") from e
    if prof.target_speed != normal.target_speed:
        return 1.0 if prof.target_speed > normal.target_speed else -1.0
    if prof.time_wanted != normal.time_wanted:
        return 1.0 if prof.time_wanted < normal.time_wanted else -1.0
    raise ValueError(f"style {style!r} has the normal profile's speed and headway: nothing to mine against")


def _custom_rules(style: str):
    """The ``mining:`` rules of a style file, or ``None`` (the built-in styles, a file without them)."""
    if style in STYLES:
        return None
    from trajhf_rl.data.profiles import ProfileError, style_rules

    try:
        return style_rules(style).mining
    except ProfileError as e:
        raise ValueError(f"preference mining knows {STYLES} and the profiles in envs/styles; {e}") from e


def _hw(x: torch.Tensor, cap: float = 6.0) -> torch.Tensor:
    return torch.nan_to_num(x, nan=cap).clamp(max=cap)


def highway_rules(
    scenes: TensorDict,
    style: str,
    *,
    min_ade: float = 1.0,
    min_speed_diff: float = 1.0,
    min_headway_diff: float = 0.5,
    onset_s: float = 1.5,
) -> tuple[torch.Tensor, Counter]:
    """Preference-scenario and key-frame masks for highway scenes with counterfactual futures.

    A style whose file declares ``mining:`` rules (:func:`~trajhf_rl.data.profiles.style_rules`) is
    mined by those instead of the built-in three: a scene is a preference scenario when one rule's
    statistic differs from the counterfactual's by at least its ``min_diff`` in its direction (and the
    futures are ``min_ade`` apart); the onset key-frame check applies, the under-way check only to a
    lane-change rule."""
    custom = _custom_rules(style)
    sign = 1.0 if custom else _check_style(style)
    if PREF.counterfactual not in scenes.keys(include_nested=True):
        raise MissingCounterfactualError(
            "highway preference mining needs counterfactual futures ('pref.counterfactual_future'): "
            "generate the scenes with `trajhf-rl data highway ... --counterfactual normal`"
        )
    fut, cf = scenes.get(SCENE.future), scenes.get(PREF.counterfactual)
    st, sc = style_statistics(scenes), style_statistics(scenes, cf)
    counts: Counter = Counter({"input": int(scenes.batch_size[0])})
    dist = (fut[..., :2] - cf[..., :2]).norm(dim=-1)
    far = dist.mean(-1) >= min_ade
    if custom:
        masks = {}
        for r in custom:
            a, b = st[r.statistic], sc[r.statistic]
            if r.statistic == "headway":
                a, b = _hw(a), _hw(b)
            masks[f"{r.statistic}_{r.direction}"] = r.signed(a - b) >= max(r.min_diff, 1e-6)
        lc = [r for r in custom if r.statistic == "lane_change"]
        lane = masks[f"lane_change_{lc[0].direction}"] if lc else torch.zeros_like(far)
        speed = torch.zeros_like(far)
    else:
        lc_s, lc_c = st["lane_change"] > 0, sc["lane_change"] > 0
        lane = (lc_s & ~lc_c) if sign > 0 else (~lc_s & lc_c)
        speed = sign * (st["speed"] - sc["speed"]) >= min_speed_diff
        headway = sign * (_hw(sc["headway"]) - _hw(st["headway"])) >= min_headway_diff
        masks = {"lane_change": lane, "speed": speed, "headway": headway}
    for name, m in masks.items():
        counts[f"rule_{name}"] = int((m & far).sum())
    scenario = torch.stack(list(masks.values())).any(0) & far
    counts["preference_scenarios"] = int(scenario.sum())
    # key frames
    onset_idx = torch.where(
        (dist > 0.5).any(-1), (dist > 0.5).float().argmax(-1), torch.full_like(dist[:, 0], 99).long()
    )
    onset = (onset_idx + 1).float() * 0.5
    too_early = scenario & (onset > onset_s)
    hist = scenes.get(SCENE.ego_history)
    lateral_moving = (hist[:, -2, 1].abs() > 0.5) & scenes.get(SCENE.ego_history_mask)[:, -2]
    acc0 = scenes.get(SCENE.ego_state)[:, 1]
    under_way = scenario & ~too_early & ((lane & lateral_moving) | (~lane & speed & (sign * acc0 > 1.0)))
    counts["dropped_too_early"] = int(too_early.sum())
    counts["dropped_under_way"] = int(under_way.sum())
    keep = scenario & ~too_early & ~under_way
    counts["key_frames"] = int(keep.sum())
    return keep, counts


def accepted_gap(scenes: TensorDict) -> torch.Tensor:
    """For a lane change: the distance (m) from the ego's final position to the nearest neighbour
    in the target lane at the last step (NaN without a lane change or neighbour)."""
    fut = scenes.get(SCENE.future)[:, -1, :2]
    af, am = scenes.get(SCENE.agents_future)[:, :, -1], scenes.get(SCENE.agents_future_mask)[:, :, -1]
    same_lane = am & ((af[..., 1] - fut[:, None, 1]).abs() < 1.8)
    d = torch.where(same_lane, (af[..., 0] - fut[:, None, 0]).abs(), torch.full_like(af[..., 0], float("inf")))
    g = d.min(-1).values
    lc = style_statistics(scenes)["lane_change"] > 0
    return torch.where(lc & torch.isfinite(g), g, torch.full_like(g, float("nan")))


def _pct(x: torch.Tensor, q: float) -> float:
    v = x[torch.isfinite(x)]
    return float(torch.quantile(v, q)) if v.numel() else float("nan")


def ngsim_rules(scenes: TensorDict, style: str, *, min_speed: float = 2.0) -> tuple[torch.Tensor, Counter, dict]:
    """Percentile rules and key frames for real-driving scenes; returns mask, counts and the thresholds."""
    hit, counts, thr = ngsim_preference_scenarios(scenes, style, min_speed=min_speed)
    keep = first_of_runs(scenes, hit)
    counts["dropped_under_way"] = int((hit & ~keep).sum())
    counts["key_frames"] = int(keep.sum())
    return keep, counts, thr


def ngsim_preference_scenarios(
    scenes: TensorDict, style: str, *, min_speed: float = 2.0
) -> tuple[torch.Tensor, Counter, dict]:
    """The percentile rules alone (no key frames): mask of the preference scenarios, counts, thresholds.

    A style with ``mining:`` rules in its file: each rule's statistic above the moving scenes' P75
    (``higher``) or below their P25 (``lower``)."""
    custom = _custom_rules(style)
    sign = 1.0 if custom else _check_style(style)
    st = style_statistics(scenes)
    v0 = scenes.get(SCENE.ego_state)[:, 0]
    moving = v0 > min_speed
    rel = st["speed"] - traffic_speed(scenes)
    hw = st["headway"]
    gap = accepted_gap(scenes)
    counts: Counter = Counter({"input": int(scenes.batch_size[0]), "moving": int(moving.sum())})
    m = moving
    thr = {
        "headway_p25": _pct(hw[m], 0.25),
        "headway_p75": _pct(hw[m], 0.75),
        "speed_rel_p25": _pct(rel[m], 0.25),
        "speed_rel_p75": _pct(rel[m], 0.75),
        "acc_abs_p75": _pct(st["acc_abs"][m], 0.75),
        "jerk_p75": _pct(st["jerk"][m], 0.75),
        "gap_p25": _pct(gap[m], 0.25),
        "gap_p50": _pct(gap[m], 0.5),
    }
    if custom:
        rules = {}
        for r in custom:
            x = hw if r.statistic == "headway" else st[r.statistic]
            q = 0.75 if r.direction == "higher" else 0.25
            thr[f"{r.statistic}_p{int(q * 100)}"] = _pct(x[m], q)
            t = thr[f"{r.statistic}_p{int(q * 100)}"]
            rules[f"{r.statistic}_{r.direction}"] = x > t if r.direction == "higher" else x < t
        veto = torch.zeros_like(moving)
    elif sign > 0:
        rules = {
            "short_headway": hw < thr["headway_p25"],
            "fast_for_traffic": rel > thr["speed_rel_p75"],
            "harsh_acceleration": (st["acc_abs"] > thr["acc_abs_p75"]) & (st["jerk"] > thr["jerk_p75"]),
            "tight_lane_change": gap < thr["gap_p25"],
        }
        veto = torch.zeros_like(moving)
    else:
        rules = {"long_headway": hw > thr["headway_p75"], "slow_for_traffic": rel < thr["speed_rel_p25"]}
        veto = gap < thr["gap_p50"]
    hit = torch.zeros_like(moving)
    for name, r in rules.items():
        r = r & moving & ~veto
        counts[f"rule_{name}"] = int(r.sum())
        hit |= r
    counts["preference_scenarios"] = int(hit.sum())
    return hit, counts, thr


def first_of_runs(scenes: TensorDict, hit: torch.Tensor) -> torch.Tensor:
    """Key frames: the first scene of each run of consecutive (0.5 s apart) hits of one recorded car."""
    rec, t = scenes.get(SCENE.recording_id), scenes.get(SCENE.time)
    order = np.lexsort((t.numpy(), rec.numpy()))
    keep = torch.zeros_like(hit)
    prev_rec, prev_t, prev_hit = None, None, False
    for i in order:
        r_, t_, h_ = int(rec[i]), float(t[i]), bool(hit[i])
        consecutive = prev_rec == r_ and prev_t is not None and abs(t_ - prev_t - 0.5) < 1e-3
        if h_ and not (consecutive and prev_hit):
            keep[i] = True
        prev_rec, prev_t, prev_hit = r_, t_, h_
    return keep


def ngsim_normal_driving(scenes: TensorDict, *, min_speed: float = 2.0) -> tuple[torch.Tensor, dict]:
    """Recorded scenes that are a preference scenario of neither built-in style (the middle of every
    percentile rule, and the stopped scenes): the pretraining set of a *normal* planner for
    recorded driving, the counterpart of the highway normal profile. Returns the mask and counts."""
    normal = torch.ones(scenes.batch_size[0], dtype=torch.bool)
    counts = {"input": int(scenes.batch_size[0])}
    for style in STYLES:
        hit, _, _ = ngsim_preference_scenarios(scenes, style, min_speed=min_speed)
        counts[f"dropped_{style}_scenarios"] = int((hit & normal).sum())
        normal &= ~hit
    counts["kept"] = int(normal.sum())
    return normal, counts


@torch.no_grad()
def model_rejection(
    planner, scenes: TensorDict, *, k: int = 8, reject_below: float = 0.3, seed: int = 0, batch_size: int = 64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep mask (minADE@K >= ``reject_below``) and the minADE of every scene."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(0, scenes.batch_size[0], batch_size):
        b = scenes[i : i + batch_size]
        s = planner.sample(b, k, generator=g, check=False)
        out.append(displacement_metrics(s.get("samples"), b.get(SCENE.future)).get("min_ade"))
    min_ade = torch.cat(out) if out else torch.zeros(0)
    return min_ade >= reject_below, min_ade


def mine_preferences(
    scenes: TensorDict, style: str, source: str, planner=None, *, reject_below: float = 0.3, k: int = 8, **rule_kw
) -> tuple[TensorDict, dict]:
    """Apply the source's rules, key frames and (with a planner) model rejection; return D_p and counts."""
    if source == "highway":
        keep, counts = highway_rules(scenes, style, **rule_kw)
        thresholds: dict = {}
    elif source == "commonroad":
        keep, counts, thresholds = ngsim_rules(scenes, style)
    else:
        raise ValueError(f"unknown source {source!r} (expected 'highway' or 'commonroad')")
    idx = keep.nonzero().flatten()
    kept = scenes[idx]
    if planner is not None and len(idx):
        ok, min_ade = model_rejection(planner, kept, k=k, reject_below=reject_below)
        counts["dropped_covered_by_planner"] = int((~ok).sum())
        counts["planner_min_ade_median"] = float(min_ade.median())
        kept = kept[ok.nonzero().flatten()]
    counts["kept"] = int(kept.batch_size[0])
    return kept, {"counts": dict(counts), "thresholds": thresholds, "reject_below": reject_below}
