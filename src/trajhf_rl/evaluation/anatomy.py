"""Why a planner collides in closed loop: what its safety checks saw in the seconds before.

:func:`collision_anatomy` drives a planner as it loads (with or without its safety selection) and
records, at every replan, how many of its K samples pass each safety check of
:data:`trajhf_rl.modules.safety_select.SELECT_TERMS`, the ego's speed, the gap to the leader in its
lane and the leader's speed. Each episode that ends in an at-fault collision is then classified by
the replans of its last ``window_s`` seconds (docs/safety.md, "Why the finetuned planner collides"):

- ``no sample passed``: at some replan none of the K samples passed the collision check: the
  selection had nothing safe to choose from (more samples or a fallback plan is the lever);
- ``leader braked``: samples passed, and the leader slowed by more than ``brake_mps`` in the window:
  the checks' constant-velocity projection missed the leader's reaction (a reaction-aware check or a
  longer look-ahead is the lever);
- ``passed, no braking``: samples passed and the leader kept its speed (a side collision or a cut-in
  the checks do not see; the ``kind`` says which).

``kind`` is where the car it hit was: ``ahead`` (in the ego's lane, in front: a rear-end approach) or
``side`` (another lane, or beside it).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from trajhf_rl.evaluation.stats import binomial_ci


@dataclass
class Replan:
    """One replan: ``t`` seconds since the planner took over; speeds in m/s, the gap in metres (NaN
    without a leader within 100 m); ``passed``: samples passing each check (of ``k``)."""

    t: float
    speed: float
    gap: float
    lead_speed: float
    plan_end_speed: float
    passed: dict[str, int]
    k: int


@dataclass
class EpisodeAnatomy:
    """One episode: its seed, whether and when it collided at fault, the collision's ``kind`` and
    ``cause`` (module docstring), and every replan."""

    seed: int
    collided: bool
    t_collision: float | None = None
    kind: str | None = None
    cause: str | None = None
    replans: list[Replan] = field(default_factory=list)


def _hit_kind(road, ego) -> str:
    """Where the crashed car nearest the ego is, in the ego's frame: ``ahead`` within half a lane of
    its centre line and in front, else ``side``."""
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    best, kind = math.inf, "side"
    for v in road.vehicles:
        if v is ego or not v.crashed:
            continue
        dx, dy = (v.position - ego.position).tolist()
        d = math.hypot(dx, dy)
        if d < best:
            best = d
            fx, fy = c * dx + s * dy, -s * dx + c * dy
            kind = "ahead" if fx > 0 and abs(fy) < 2.0 else "side"
    return kind


def classify(ep: EpisodeAnatomy, window_s: float = 2.0, brake_mps: float = 2.0) -> str | None:
    """The cause of ``ep``'s collision from its replans in the last ``window_s`` (None: no collision).

    Examples:
        >>> r = lambda t, n, lead: Replan(t, 30.0, 10.0, lead, 30.0, {"collision": n}, 8)
        >>> ep = EpisodeAnatomy(0, True, 3.0, "ahead", replans=[r(1.5, 3, 25.0), r(2.5, 0, 25.0)])
        >>> classify(ep)
        'no sample passed'
        >>> classify(EpisodeAnatomy(0, True, 3.0, "ahead", replans=[r(1.5, 3, 25.0), r(2.5, 2, 20.0)]))
        'leader braked'
        >>> classify(EpisodeAnatomy(0, True, 3.0, "side", replans=[r(1.5, 3, 25.0), r(2.5, 2, 25.0)]))
        'passed, no braking'
    """
    if not ep.collided or ep.t_collision is None:
        return None
    win = [r for r in ep.replans if ep.t_collision - window_s <= r.t <= ep.t_collision] or ep.replans[-1:]
    if any(r.passed.get("collision", r.k) == 0 for r in win):
        return "no sample passed"
    leads = [r.lead_speed for r in win if not math.isnan(r.lead_speed)]
    if len(leads) >= 2 and max(leads) - leads[-1] > brake_mps:
        return "leader braked"
    return "passed, no braking"


def collision_anatomy(
    planner,
    suite: str = "highway",
    seeds: list[int] | range = range(10),
    *,
    k: int = 8,
    duration_s: float = 20.0,
    window_s: float = 2.0,
    progress: bool = False,
) -> list[EpisodeAnatomy]:
    """Drive ``planner`` (a loaded planner, with or without its safety selection) on ``seeds`` and
    return each episode's :class:`EpisodeAnatomy`.

    The pass counts are those of :class:`~trajhf_rl.modules.safety_select.SafetySelectedPlanner`'s
    checks on the planner's own samples; a bare planner is checked the same way without being steered
    by them.

    Examples:
        >>> from trajhf_rl.modules.planner import load_planner  # doctest: +SKIP
        >>> planner = load_planner("runs/pipeline-aggressive/finetune/model")  # doctest: +SKIP
        >>> eps = collision_anatomy(planner, seeds=range(50))  # doctest: +SKIP
        >>> anatomy_summary(eps)["causes"]  # doctest: +SKIP
    """
    from tqdm.auto import tqdm

    from trajhf_rl.envs.closed_loop import ClosedLoopEpisode, drive_episode, leader_gap
    from trajhf_rl.modules.safety_select import SELECT_TERMS, SafetySelectedPlanner

    checker = planner if isinstance(planner, SafetySelectedPlanner) else SafetySelectedPlanner(planner, SELECT_TERMS)
    env = ClosedLoopEpisode(planner.schema, suite, duration_s=duration_s)
    out = []
    for seed in tqdm(list(seeds), desc=f"anatomy {suite}", disable=not progress):
        ep = EpisodeAnatomy(seed=int(seed), collided=False)

        def record(scene, res, ep=ep):
            samples = res.get("samples")
            with torch.no_grad():
                passed = res.get("safety_passed") if "safety_passed" in res.keys() else checker.passed(scene, samples)
            plan = res.get("plan")[0].float().cpu()
            gap, front = leader_gap(env.road, env.ego)
            ep.replans.append(
                Replan(
                    t=(env.frame - env.start_frame) * env.dt,
                    speed=float(env.ego.speed),
                    gap=gap,
                    lead_speed=math.nan if front is None else float(front.speed),
                    plan_end_speed=float(torch.linalg.vector_norm(plan[-1, :2] - plan[-2, :2]) / 0.5),
                    passed={n: int(passed[0, :, i].sum()) for i, n in enumerate(checker.term_names)},
                    k=int(samples.shape[1]),
                )
            )

        log = drive_episode(planner, env, int(seed), k=k, on_plan=record)
        hit = np.flatnonzero(log.collision)
        if hit.size:
            ep.collided = True
            ep.t_collision = float((hit[0] - log.start_frame) * log.dt)
            ep.kind = _hit_kind(env.road, env.ego)
            ep.cause = classify(ep, window_s)
        out.append(ep)
    return out


def anatomy_summary(episodes: list[EpisodeAnatomy]) -> dict:
    """Counts over ``episodes``: collisions with a 95 % Wilson interval, collisions per ``kind`` and
    ``cause``, and the share of replans where no sample passed the collision check.

    Examples:
        >>> eps = [EpisodeAnatomy(0, False), EpisodeAnatomy(1, True, 2.0, "ahead", "leader braked")]
        >>> anatomy_summary(eps)["causes"]
        {'leader braked': 1}
    """
    hits = [e for e in episodes if e.collided]
    replans = [r for e in episodes for r in e.replans]
    none_pass = sum(r.passed.get("collision", r.k) == 0 for r in replans)
    lo, hi = binomial_ci(len(hits), len(episodes))
    return {
        "episodes": len(episodes),
        "collisions": len(hits),
        "collision_rate_ci95": [lo, hi],
        "kinds": dict(Counter(e.kind for e in hits)),
        "causes": dict(Counter(e.cause for e in hits)),
        "replans": len(replans),
        "replans_no_passing_sample": none_pass,
    }


def anatomy_records(episodes: list[EpisodeAnatomy]) -> list[dict]:
    """``episodes`` as JSON-ready dicts (every replan included)."""
    return [asdict(e) for e in episodes]
