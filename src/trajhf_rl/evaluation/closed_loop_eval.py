"""Closed-loop evaluation of planners: seeded episodes, PDMS-style scores, a table and plots.

Besides PDMS, the closed-loop *style oracle* (:func:`style_oracle`) says whether a planner drives
in a target style: the style's IDM/MOBIL profile drives the same seeded episodes after the same
warm-up (:func:`profile_episodes`), and an episode counts when the planner's mean speed and
median time headway both move from a baseline's (the normal profile, or another planner on the
same seeds) toward the profile's (docs/closed_loop.md).

Examples:
    >>> res = evaluate_closed_loop("runs/pretrain/model", episodes=50)  # doctest: +SKIP
    >>> res["summary"]["pdms"], res["summary"]["mean_speed"]  # doctest: +SKIP
    >>> prof = profile_episodes("aggressive", episodes=50)  # doctest: +SKIP
    >>> style_oracle(res["logs"], prof, profile_episodes("normal", episodes=50))["toward_both"]  # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from trajhf_rl.data.profiles import style_rules
from trajhf_rl.evaluation.pdms import _ci, summarize

_WORKER: dict = {}

#: The first episode seed of each set (docs/closed_loop.md): settings chosen by a closed-loop figure are
#: chosen on the tuning seeds (0 ..; the safety rounds collect their hard states from 100000 ..); the
#: published figures come from the test seeds (500000 ..), which no choice looks at.
EPISODE_SEEDS = {"tuning": 0, "test": 500_000}


def episode_seed(seeds: str | int) -> int:
    """The first seed of a named set of :data:`EPISODE_SEEDS` (``"tuning"``, ``"test"``) or an int as is.

    Examples:
        >>> episode_seed("test"), episode_seed(7)
        (500000, 7)
    """
    if isinstance(seeds, bool) or not isinstance(seeds, (str, int)):
        raise ValueError(f"episode seeds: expected one of {sorted(EPISODE_SEEDS)} or an int, got {seeds!r}")
    if isinstance(seeds, int):
        return seeds
    if seeds not in EPISODE_SEEDS:
        raise ValueError(f"episode seeds {seeds!r}: expected one of {sorted(EPISODE_SEEDS)} or an int")
    return EPISODE_SEEDS[seeds]


def _init(
    checkpoint: str, suite: str, replan_hz: float, duration_s: float, threads: int, safety_select: bool | None = None
) -> None:
    import torch

    from trajhf_rl.envs.closed_loop import ClosedLoopEpisode
    from trajhf_rl.modules.planner import load_planner

    torch.set_num_threads(threads)
    planner = load_planner(checkpoint, safety_select=safety_select)  # None: as the checkpoint says
    _WORKER["planner"] = planner
    _WORKER["env"] = ClosedLoopEpisode(planner.schema, suite, replan_hz=replan_hz, duration_s=duration_s)


def _episode(args: tuple[int, int]):
    from trajhf_rl.envs.closed_loop import drive_episode

    seed, k = args
    return drive_episode(_WORKER["planner"], _WORKER["env"], seed, k=k)


def _episode_states(args: tuple[int, int]):
    """One episode's log and its scenes, stacked and serialised: tensors sent between processes as
    tensors each hold a file descriptor in the receiver, and a few thousand scenes of ~25 tensors run
    out of them (the pool's process dies); bytes are copied by value."""
    import io

    import torch

    from trajhf_rl.envs.closed_loop import drive_episode

    seed, k = args
    scenes: list = []
    log = drive_episode(_WORKER["planner"], _WORKER["env"], seed, k=k, scenes=scenes)
    buf = io.BytesIO()
    torch.save(torch.cat(scenes) if scenes else None, buf)
    return log, buf.getvalue()


def _run_episodes(init: tuple, fn, tasks: list, desc: str, workers: int, progress: bool) -> list:
    """``fn`` over ``tasks`` in ``workers`` processes (each initialised with ``_init(*init)``), in order."""
    bar = tqdm(total=len(tasks), desc=desc, disable=not progress)
    out = []
    try:
        if workers <= 1:
            _init(*init)
            for t in tasks:
                out.append(fn(t))
                bar.update(1)
        else:
            with ProcessPoolExecutor(workers, initializer=_init, initargs=init) as ex:
                for r in ex.map(fn, tasks):
                    out.append(r)
                    bar.update(1)
    finally:
        bar.close()
    return out


def closed_loop_states(
    checkpoint: str | os.PathLike,
    *,
    episodes: int,
    seed: int = 100_000,
    suite: str = "highway",
    replan_hz: float = 2.0,
    duration_s: float = 20.0,
    k: int = 8,
    workers: int = 1,
    progress: bool = True,
):
    """The scenes a planner plans from when it drives seeded episodes (seeds ``seed ..``), stacked [M].

    These are the states the planner's own plans lead to, which a dataset recorded with an IDM/MOBIL
    ego never shows it (closer leaders, other speeds, lateral offsets): the RL scenes beyond D_p that
    the safety terms score (docs/safety.md). The planner drives bare (without the safety selection a
    checkpoint may plan with when loaded): the states are those its own EM plans lead to. The default
    seeds start at 100000, far from the
    evaluation's (0 ..), so the states are never the evaluated episodes'. Every scene keeps its
    episode's seed as ``recording_id``; ``scene_id`` numbers them. The future is padding (there is
    none in closed loop): only rewards that do not read it (the safety terms) apply. Returns
    ``(scenes, summary)``, the summary being the episodes' closed-loop score.

    Examples:
        >>> scenes, summary = closed_loop_states("runs/pretrain/model", episodes=4)  # doctest: +SKIP
        >>> scenes.batch_size, summary["pdms"]  # doctest: +SKIP
    """
    import io

    import torch

    from trajhf_rl.keys import SCENE

    init = (str(checkpoint), suite, float(replan_hz), float(duration_s), 1, False)  # the planner's own plans
    tasks = [(seed + i, k) for i in range(episodes)]
    desc = f"closed-loop states {Path(checkpoint).parent.name}"
    results = _run_episodes(init, _episode_states, tasks, desc, workers, progress)
    logs = [log for log, _ in results]
    parts = [torch.load(io.BytesIO(blob), weights_only=False) for _, blob in results]
    parts = [p for p in parts if p is not None]
    if not parts:
        raise ValueError(f"{checkpoint}: {episodes} closed-loop episodes gave no scene to plan from")
    td = torch.cat(parts)
    td.set(SCENE.scene_id, torch.arange(td.batch_size[0], dtype=torch.int64))
    return td, summarize(logs)


def evaluate_closed_loop(
    checkpoint: str | os.PathLike,
    *,
    episodes: int = 50,
    suite: str = "highway",
    replan_hz: float = 2.0,
    duration_s: float = 20.0,
    seed: int = 0,
    k: int = 8,
    workers: int = 1,
    progress: bool = True,
    name: str | None = None,
    safety_select: bool | None = None,
) -> dict:
    """Drive ``episodes`` seeded episodes (seeds ``seed .. seed + episodes - 1``) with a planner checkpoint.

    Returns ``{"summary": summarize(logs), "logs": [EpisodeLog], ...settings}``. Episodes run in
    ``workers`` processes (each loads the checkpoint); results do not depend on the worker count.
    The planner drives as it loads (:func:`~trajhf_rl.modules.planner.load_planner`): with the safety
    selection of its samples before the EM aggregation when its checkpoint says so
    (:class:`trajhf_rl.modules.safety_select.SafetySelectedPlanner`). ``safety_select``: None (as
    saved), True (with the selection), False (bare). The result's ``safety_select`` names the checks
    it drove with (None: none).
    """
    terms = effective_selection(checkpoint, safety_select)
    init = (str(checkpoint), suite, float(replan_hz), float(duration_s), 1, safety_select)
    tasks = [(seed + i, k) for i in range(episodes)]
    desc = f"closed loop {name or Path(checkpoint).parent.name}"
    logs = _run_episodes(init, _episode, tasks, desc, workers, progress)
    return {
        "checkpoint": str(checkpoint),
        "suite": suite,
        "replan_hz": replan_hz,
        "duration_s": duration_s,
        "seed": seed,
        "k": k,
        "safety_select": list(terms) if terms else None,
        "summary": summarize(logs),
        "logs": logs,
    }


def effective_selection(checkpoint: str | os.PathLike, safety_select: bool | None) -> tuple[str, ...] | None:
    """The safety checks a checkpoint drives with: as saved (``None``), the default ones (True) or none."""
    from trajhf_rl.modules.planner import saved_safety_select
    from trajhf_rl.modules.safety_select import SELECT_TERMS

    if safety_select is None:
        return saved_safety_select(checkpoint)
    return tuple(SELECT_TERMS) if safety_select else None


def _profile_task(args: tuple) -> dict:
    from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile
    from trajhf_rl.envs.closed_loop import profile_rollout

    suite_name, seed, profile, warmup, duration_s = args
    suite = ScenarioSuite.load(suite_name)
    freq = int(suite.simulation_frequency)
    start = int(round(suite.warmup_s * freq))
    frames = start + int(round(duration_s * freq)) + 1
    r = profile_rollout(
        suite,
        seed,
        StyleProfile.load(profile),
        frames,
        warmup=StyleProfile.load(warmup),
        switch_frame=start,
        stop_at_end=True,  # where a planner's episode on a road that ends would end too
    )
    return {
        "seed": seed,
        "start_frame": start,
        "dt": 1.0 / freq,
        "speed": r["speed"],
        "headway": r["headway"],
        "x": r["x"],
        "lane": r["lane"],
    }


def profile_episodes(
    profile: str,
    *,
    episodes: int = 50,
    suite: str = "highway",
    duration_s: float = 20.0,
    seed: int = 0,
    warmup: str = "normal",
    workers: int = 1,
) -> list[dict]:
    """The IDM/MOBIL ``profile`` in the planner's seat on the closed-loop episodes' seeds.

    ``warmup`` drives the suite's warm-up (as in :class:`~trajhf_rl.envs.closed_loop.ClosedLoopEpisode`),
    then ``profile`` drives ``duration_s`` seconds. Returns per episode ``{"seed", "start_frame",
    "speed" [F], "headway" [F], "x" [F], "lane" [F]}``, the input of :func:`style_oracle`.
    """
    tasks = [(suite, seed + i, profile, warmup, float(duration_s)) for i in range(episodes)]
    if workers <= 1:
        return [_profile_task(t) for t in tasks]
    with ProcessPoolExecutor(workers) as ex:
        return list(ex.map(_profile_task, tasks))


def _episode_frames(run) -> dict:
    """An :class:`~trajhf_rl.envs.closed_loop.EpisodeLog` or a :func:`profile_episodes` entry as arrays."""
    if isinstance(run, dict):
        return run
    return {
        "seed": run.seed,
        "start_frame": run.start_frame,
        "dt": run.dt,
        "speed": run.ego[:, 3],
        "headway": run.headway,
        "lane": run.lane,
    }


def _speed_headway(run: dict, stop: int) -> tuple[float, float]:
    drive = slice(run["start_frame"], stop)
    hw = run["headway"][drive]
    hw = hw[np.isfinite(hw)]
    return float(np.mean(run["speed"][drive])), float(np.median(hw)) if len(hw) else float("nan")


def _lane_changes(run: dict, stop: int, min_frames: int) -> float:
    from trajhf_rl.envs.closed_loop import lane_changes

    lane = run.get("lane")
    if lane is None:
        return float("nan")
    return float(lane_changes(np.asarray(lane)[run["start_frame"] : stop], min_frames))


def episode_statistic(run: dict, name: str, stop: int, lane_min_frames: int = 5) -> float:
    """One style statistic of an episode over its planner-driven frames up to ``stop``: ``speed``
    (mean), ``headway`` (median where there is a leader), ``acc`` (mean), ``acc_abs`` (mean |a|),
    ``jerk`` (RMS), from the speed trace at the run's ``dt``, or ``lane_change`` (count).

    Examples:
        >>> run = {"start_frame": 0, "dt": 0.5, "speed": np.array([10.0, 11.0, 12.0]), "headway": np.ones(3)}
        >>> episode_statistic(run, "acc", 3), episode_statistic(run, "jerk", 3)
        (2.0, 0.0)
    """
    if name in ("speed", "headway"):
        return _speed_headway(run, stop)[0 if name == "speed" else 1]
    if name == "lane_change":
        return _lane_changes(run, stop, lane_min_frames)
    v = np.asarray(run["speed"], float)[run["start_frame"] : stop]
    acc = np.diff(v) / float(run.get("dt", 0.1))
    if name == "acc":
        return float(acc.mean()) if len(acc) else float("nan")
    if name == "acc_abs":
        return float(np.abs(acc).mean()) if len(acc) else float("nan")
    if name == "jerk":
        jerk = np.diff(acc) / float(run.get("dt", 0.1))
        return float(np.sqrt((jerk**2).mean())) if len(jerk) else float("nan")
    raise ValueError(f"unknown episode statistic {name!r}")


def style_oracle(
    planner: list,
    style: list,
    baseline: list,
    *,
    min_delta: float = 0.0,
    lane_min_frames: int = 5,
    statistics: dict[str, float] | None = None,
) -> dict:
    """The closed-loop style oracle: does a planner drive toward a style's profile, episode by episode?

    ``planner``, ``style`` and ``baseline`` are runs on the same seeds (episode logs of a planner, or
    :func:`profile_episodes`). Per episode, over the frames all three drove (a collision ends a
    planner's episode early), the mean speed v and the median time headway h to the leader: the
    episode moves toward the style in speed when v_planner - v_baseline has the sign of v_style -
    v_baseline (and is larger than ``min_delta`` in size), in headway likewise; ``toward_both`` is the
    share of episodes that move toward it in both (headway only counts where all three had a
    leader within 100 m; an episode without one is judged on speed). Also the mean speed
    difference and the median headway difference against the baseline, for the planner and for
    the style's profile, with normal 95 % intervals of the mean.

    Lane changes (the third mining rule; :func:`~trajhf_rl.envs.closed_loop.lane_changes`, a change
    counting once the new lane is held ``lane_min_frames`` frames): per episode the planner's count
    against the baseline's, toward the profile's where the profile's count differs from the
    baseline's (``toward_lane_changes``, over those episodes only); the mean counts per episode
    (``lane_changes``, ``baseline_lane_changes``, ``style_lane_changes``); ``toward_all`` asks for
    speed, headway and, where the profile changed lanes differently, lane changes.

    ``statistics``: a style's own oracle statistics (a style file's ``oracle:`` section, e.g. jerk and
    |acceleration| for a smooth style): per statistic ``toward_<name>`` (the planner's value moves from
    the baseline's toward the profile's, episodes where the profile differs from the baseline) and
    ``delta_<name>``, and ``toward_statistics``, the share of episodes that move toward it in all of them.

    Examples:
        >>> ep = lambda v, h: {"seed": 0, "start_frame": 0, "speed": np.full(5, v), "headway": np.full(5, h)}
        >>> r = style_oracle([ep(24.0, 1.5)], [ep(28.0, 1.0)], [ep(22.0, 2.0)])
        >>> r["toward_speed"], r["toward_headway"], r["toward_both"], r["delta_speed"]
        (1.0, 1.0, 1.0, 2.0)
    """
    if not len(planner) == len(style) == len(baseline):
        raise ValueError(
            f"style_oracle: the runs must cover the same episodes, got {len(planner)} planner, {len(style)} style "
            f"and {len(baseline)} baseline episodes"
        )
    sp, hw, both, dv, dh, sv, sh = [], [], [], [], [], [], []
    lc_p, lc_b, lc_s, lc_toward, allw = [], [], [], [], []
    stat_toward: dict[str, list] = {}
    stat_delta: dict[str, list] = {}
    stat_all: list = []
    for p, s, b in zip(planner, style, baseline, strict=True):
        p, s, b = _episode_frames(p), _episode_frames(s), _episode_frames(b)
        if not p["seed"] == s["seed"] == b["seed"]:
            raise ValueError(f"style_oracle: episode seeds differ ({p['seed']}, {s['seed']}, {b['seed']})")
        stop = min(len(p["speed"]), len(s["speed"]), len(b["speed"]))
        if stop <= p["start_frame"]:
            continue
        (vp, hp), (vs, hs), (vb, hb) = (_speed_headway(r, stop) for r in (p, s, b))
        ok_v = (vp - vb) * np.sign(vs - vb) > min_delta
        sp.append(ok_v)
        dv.append(vp - vb)
        sv.append(vs - vb)
        if np.isfinite([hp, hs, hb]).all():
            ok_h = (hp - hb) * np.sign(hs - hb) > min_delta
            hw.append(ok_h)
            dh.append(hp - hb)
            sh.append(hs - hb)
            both.append(ok_v and ok_h)
        else:
            both.append(ok_v)
        lp, ls, lb = (_lane_changes(r, stop, lane_min_frames) for r in (p, s, b))
        ok_all = both[-1]
        if np.isfinite([lp, ls, lb]).all():
            lc_p.append(lp)
            lc_s.append(ls)
            lc_b.append(lb)
            if ls != lb:
                ok_l = (lp - lb) * np.sign(ls - lb) > 0
                lc_toward.append(ok_l)
                ok_all = ok_all and ok_l
        allw.append(ok_all)
        if statistics:
            ok_stats = True
            for name in statistics:
                vp, vs, vb = (episode_statistic(r, name, stop, lane_min_frames) for r in (p, s, b))
                if not np.isfinite([vp, vs, vb]).all() or vs == vb:
                    continue
                ok = bool((vp - vb) * np.sign(vs - vb) > min_delta)
                stat_toward.setdefault(name, []).append(ok)
                stat_delta.setdefault(name, []).append(vp - vb)
                ok_stats = ok_stats and ok
            stat_all.append(ok_stats)
    if not sp:
        raise ValueError("style_oracle: no episode was driven by the planner")
    m = lambda v: float(np.mean(v)) if len(v) else float("nan")  # noqa: E731
    return {
        "episodes": len(sp),
        "toward_speed": m(sp),
        "toward_headway": m(hw),
        "toward_both": m(both),
        "delta_speed": m(dv),
        "delta_speed_ci95": _ci(dv),
        "delta_headway": m(dh),
        "delta_headway_ci95": _ci(dh),
        "style_delta_speed": m(sv),
        "style_delta_headway": m(sh),
        "lane_changes": m(lc_p),
        "baseline_lane_changes": m(lc_b),
        "style_lane_changes": m(lc_s),
        "lane_change_episodes": len(lc_toward),
        "toward_lane_changes": m(lc_toward),
        "toward_all": m(allw),
        **(
            {
                **{f"toward_{k}": m(stat_toward.get(k, [])) for k in statistics},
                **{f"delta_{k}": m(stat_delta.get(k, [])) for k in statistics},
                "toward_statistics": m(stat_all),
            }
            if statistics
            else {}
        ),
    }


def profile_summary(runs: list[dict]) -> dict:
    """Mean speed and headway quantiles over a profile's driven frames (the planners' table columns)."""
    sp = np.concatenate([r["speed"][r["start_frame"] :] for r in runs])
    hw = np.concatenate([r["headway"][r["start_frame"] :] for r in runs])
    hw = hw[np.isfinite(hw)]
    q = np.percentile(hw, [25, 50, 75]) if len(hw) else [float("nan")] * 3
    return {
        "episodes": len(runs),
        "mean_speed": float(sp.mean()),
        "headway_median": float(q[1]),
        "headway_q25": float(q[0]),
        "headway_q75": float(q[2]),
        "headway_share_under_1s": float((hw < 1.0).mean()) if len(hw) else float("nan"),
    }


def style_table(results: dict) -> str:
    """A Markdown table of :func:`compare_closed_loop`'s style oracle ("" without one): per planner its
    target style, the move from the baseline in mean speed and median headway (the target profile's
    own move beside it) and the shares of episodes that move toward the target; then the profiles'
    speed and headway on the same episodes."""
    st = results.get("style")
    if not st:
        return ""
    lines = [
        f"Closed-loop style oracle, against {st['baseline']} on the same episodes (profile: the target style's "
        "IDM/MOBIL driver after the same warm-up; ± a 95 % t-interval):",
        "",
        "| planner | baseline | target | episodes | mean speed - baseline (m/s) | profile's | median headway - "
        "baseline (s) | profile's | lane changes / episode (baseline, profile) | toward the target: speed | headway "
        "| both | lane changes (episodes) | all |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    f2 = lambda v: "-" if v is None or not np.isfinite(v) else f"{v:.2f}"  # noqa: E731
    for name, o in st["oracle"].items():
        lc = f"{f2(o.get('lane_changes'))} ({f2(o.get('baseline_lane_changes'))}, {f2(o.get('style_lane_changes'))})"
        lines.append(
            f"| {name} | {o.get('baseline', st['baseline'])} | {o['target']} | {o['episodes']} | "
            f"{o['delta_speed']:+.2f} ± {o['delta_speed_ci95']:.2f} | "
            f"{o['style_delta_speed']:+.2f} | {o['delta_headway']:+.2f} ± {o['delta_headway_ci95']:.2f} | "
            f"{o['style_delta_headway']:+.2f} | {lc} | {o['toward_speed']:.2f} | {o['toward_headway']:.2f} | "
            f"{o['toward_both']:.2f} | {f2(o.get('toward_lane_changes'))} ({o.get('lane_change_episodes', 0)}) | "
            f"{f2(o.get('toward_all'))} |"
        )
    lines += ["", "| profile | episodes | mean speed (m/s) | headway median [IQR] (s) | headway < 1 s |"]
    lines.append("|---|---|---|---|---|")
    for name, s in st["profiles"].items():
        lines.append(
            f"| {name} | {s['episodes']} | {s['mean_speed']:.2f} | {s['headway_median']:.2f} "
            f"[{s['headway_q25']:.2f}, {s['headway_q75']:.2f}] | {s['headway_share_under_1s']:.3f} |"
        )
    return "\n".join(lines)


def compare_closed_loop(
    checkpoints: dict[str, str | os.PathLike],
    *,
    style: str | dict[str, str] | None = None,
    baseline: str | dict[str, str] | None = None,
    episodes: int = 50,
    suite: str = "highway",
    replan_hz: float = 2.0,
    duration_s: float = 20.0,
    seed: int = 0,
    k: int = 8,
    workers: int = 1,
    progress: bool = True,
    safety_select: Iterable[str] | dict[str, bool | None] = (),
    cache_dir: str | os.PathLike | None = None,
    cache_key: str | None = None,
) -> tuple[dict, dict[str, list], dict[str, list[dict]]]:
    """Every planner on the same seeded episodes, and with ``style`` the closed-loop style oracle.

    Each planner drives as its checkpoint loads (:func:`~trajhf_rl.modules.planner.load_planner`:
    with safety selection of its samples when its ``config.json`` says so). ``safety_select``
    overrides that: the planners named (keys of ``checkpoints``) drive with the selection, or
    ``{planner: True | False | None}`` (None: as saved); a checkpoint may appear twice under two
    names, with and without it. Each planner's result names the checks it drove with.

    ``cache_dir``: each planner's episodes and each profile's are kept there (one pickle per planner
    and per profile) and reused by a later call with the same checkpoint files, settings and
    ``cache_key`` (default: :func:`code_fingerprint`, so editing the package or the suites and styles
    drives again): adding a planner to a comparison drives only that planner.

    ``style``: one target style for every planner, or ``{planner: style}`` (planners left out get
    no oracle). ``baseline``: the planner (a key of ``checkpoints``) the oracle measures the move
    from, or ``{planner: its baseline}`` (each finetuned planner against the pretrained planner
    driven the same way, e.g. both with the selection); None: the ``normal`` profile, the warm-up's
    driver, continuing in the planner's place. A baseline gets no oracle of its own.
    Returns ``(results, runs, profiles)``: the JSON-ready results (``planners``: each planner's
    settings and :func:`~trajhf_rl.evaluation.pdms.summarize` summary; ``style``: the oracle per
    planner, each with its ``baseline``, and the profiles' summaries), the episode logs per planner
    and the profiles' runs (for :func:`save_closed_loop_plot`).

    Examples:
        >>> res, runs, prof = compare_closed_loop(  # doctest: +SKIP
        ...     {"w/o FT": "runs/pipeline-aggressive/baseline/model",
        ...      "aggressive": "runs/pipeline-aggressive/finetune/model"},
        ...     style={"aggressive": "aggressive"}, baseline="w/o FT", episodes=10)
        >>> table = style_table(res)  # a Markdown table  # doctest: +SKIP
    """
    names = set(checkpoints)
    bases = {n: baseline for n in checkpoints} if isinstance(baseline, str) else dict(baseline or {})
    bad = sorted({b for b in bases.values() if b is not None} - names) + sorted(set(bases) - names)
    if bad:
        raise ValueError(f"baseline names planners {bad} not among {sorted(checkpoints)}")
    overrides = dict(safety_select) if isinstance(safety_select, dict) else dict.fromkeys(safety_select, True)
    if set(overrides) - names:
        raise ValueError(
            f"safety_select names planners {sorted(set(overrides) - names)} not among {sorted(checkpoints)}"
        )
    targets = {n: style for n in checkpoints} if isinstance(style, str) else dict(style or {})
    unknown = sorted(set(targets) - names)
    if unknown:
        raise ValueError(f"style names planners {unknown} that are not among {sorted(checkpoints)}")
    results: dict = {"suite": suite, "episodes": episodes, "replan_hz": replan_hz, "duration_s": duration_s}
    if cache_dir is not None and cache_key is None:
        cache_key = code_fingerprint()
    settings = {"episodes": episodes, "suite": suite, "replan_hz": replan_hz, "duration_s": duration_s, "seed": seed}
    planners, runs = {}, {}
    for name, path in checkpoints.items():
        select = overrides.get(name)
        terms = effective_selection(path, select)
        key = {"checkpoint": checkpoint_digest(path), "k": k, "safety_select": list(terms or []), **settings}
        r = _cached(
            cache_dir,
            "planner",
            {**key, "code": cache_key},
            lambda path=path, name=name, select=select: evaluate_closed_loop(
                path,
                episodes=episodes,
                suite=suite,
                replan_hz=replan_hz,
                duration_s=duration_s,
                seed=seed,
                k=k,
                workers=workers,
                progress=progress,
                name=name,
                safety_select=select,
            ),
        )
        r = {**r, "checkpoint": str(path)}
        runs[name] = r.pop("logs")
        planners[name] = r
    results["planners"] = planners
    profiles: dict[str, list[dict]] = {}
    for b in set(bases.values()):
        targets.pop(b, None)
    if targets:
        kw = {"episodes": episodes, "suite": suite, "duration_s": duration_s, "seed": seed, "workers": workers}
        for name in ["normal", *dict.fromkeys(targets.values())]:
            if name not in profiles:
                profiles[name] = _cached(
                    cache_dir,
                    "profile",
                    {"profile": name, **{k: v for k, v in kw.items() if k != "workers"}, "code": cache_key},
                    lambda name=name: profile_episodes(name, **kw),
                )
        oracle = {}
        for n, t in targets.items():
            b = bases.get(n)
            base = runs[b] if b is not None else profiles["normal"]
            o = style_oracle(runs[n], profiles[t], base, statistics=style_rules(t).oracle)
            oracle[n] = {"target": t, "baseline": b or "the normal profile", **o}
        shown = {o["baseline"] for o in oracle.values()}
        results["style"] = {
            "baseline": shown.pop() if len(shown) == 1 else "per planner (each row's baseline)",
            "oracle": oracle,
            "profiles": {n: profile_summary(p) for n, p in profiles.items()},
        }
    return results, runs, profiles


def checkpoint_digest(path: str | os.PathLike) -> str:
    """A short SHA-256 of a checkpoint: a file's bytes, or a folder's files (names and bytes, sorted).

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "model.safetensors").write_bytes(b"weights")
        >>> len(checkpoint_digest(d))
        16
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: checkpoint not found")
    h = hashlib.sha256()
    for f in [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()):
        h.update(str(f.relative_to(p) if f != p else f.name).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def code_fingerprint() -> str:
    """A short SHA-256 of what closed-loop episodes depend on besides the checkpoint: the package's
    Python sources and the suite and style files (``envs/``)."""
    from trajhf_rl.data.profiles import envs_dir

    pkg = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for root, pattern in ((pkg, "*.py"), (envs_dir(), "*.yaml")):
        for f in sorted(root.rglob(pattern)):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _cached(cache_dir: str | os.PathLike | None, kind: str, key: dict, compute: Callable[[], object]):
    """``compute()``, kept in ``cache_dir/KIND-HASH.pkl`` under the hash of ``key`` (None: no cache).
    Written through a temporary file, so an interrupted run leaves no half-written entry."""
    if cache_dir is None:
        return compute()
    key = json.loads(json.dumps(key, sort_keys=True, default=str))  # the form it is stored and compared in
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    f = Path(cache_dir) / f"{kind}-{digest}.pkl"
    if f.is_file():
        with open(f, "rb") as fh:
            entry = pickle.load(fh)
        if entry.get("key") == key:
            return entry["value"]
    value = compute()
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        pickle.dump({"key": key, "value": value}, fh)
    os.replace(tmp, f)
    return value


SEED_SUMMARY_KEYS = (
    "pdms",
    "nc",
    "dac",
    "ep",
    "ttc",
    "c",
    "collision_rate",
    "offroad_rate",
    "mean_speed",
    "headway_median",
)
SEED_ORACLE_KEYS = (
    "delta_speed",
    "delta_headway",
    "style_delta_speed",
    "style_delta_headway",
    "baseline_lane_changes",
    "style_lane_changes",
    "toward_speed",
    "toward_headway",
    "toward_both",
    "lane_changes",
    "toward_lane_changes",
    "toward_all",
)


def seed_figures(results: dict, names: list[str], ci) -> dict:
    """Mean and interval over several planners of one configuration (its seeds) in a
    :func:`compare_closed_loop` result: ``{key: {"mean", "ci95", "per_seed"}}`` for the summary keys
    and, where the planners have one, the style oracle's. ``ci(values) -> (mean, half-width)``."""
    figs = {}
    for key in SEED_SUMMARY_KEYS:
        vals = [results["planners"][n]["summary"].get(key) for n in names]
        m, h = ci(vals)
        figs[key] = {"mean": m, "ci95": h, "per_seed": vals}
    oracle = (results.get("style") or {}).get("oracle") or {}
    if all(n in oracle for n in names):
        for key in SEED_ORACLE_KEYS:
            vals = [oracle[n].get(key) for n in names]
            m, h = ci(vals)
            figs[key] = {"mean": m, "ci95": h, "per_seed": vals}
    return figs


COLUMNS = (
    ("PDMS", "pdms"),
    ("NC", "nc"),
    ("DAC", "dac"),
    ("EP", "ep"),
    ("TTC", "ttc"),
    ("C", "c"),
    ("collision rate [95 % Wilson]", "collision_rate"),
    ("off-road rate [95 % Wilson]", "offroad_rate"),
    ("mean speed (m/s)", "mean_speed"),
    ("headway median [IQR] (s)", None),
    ("headway < 1 s", "headway_share_under_1s"),
)


def closed_loop_table(results: dict[str, dict]) -> str:
    """A Markdown table of ``{name: summary}``: PDMS with its 95 % t-interval, the collision and
    off-road rates with their 95 % Wilson intervals."""
    head = "| planner | episodes | " + " | ".join(c for c, _ in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for name, s in results.items():
        cells = []
        for _label, key in COLUMNS:
            if key is None:
                cells.append(f"{s['headway_median']:.2f} [{s['headway_q25']:.2f}, {s['headway_q75']:.2f}]")
            elif key == "pdms":
                cells.append(f"{s['pdms']:.3f} ± {s['pdms_ci95']:.3f}")
            elif key == "mean_speed":
                cells.append(f"{s[key]:.2f}")
            elif key in ("collision_rate", "offroad_rate") and f"{key}_ci95" in s:
                lo, hi = s[f"{key}_ci95"]
                cells.append(f"{s[key]:.3f} [{lo:.3f}, {hi:.3f}]")
            else:
                cells.append(f"{s[key]:.3f}")
        lines.append(f"| {name} | {s['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def save_closed_loop_plot(
    runs: dict[str, list], path: str | os.PathLike, profiles: dict[str, list[dict]] | None = None
) -> Path:
    """Speed and time-headway distributions of the planner-driven frames, one line per planner, and
    dashed lines for the IDM/MOBIL ``profiles`` (:func:`profile_episodes`) driving the same episodes."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    series = [(name, [_episode_frames(r) for r in logs], "-") for name, logs in runs.items()]
    series += [(f"{name} profile", prof, "--") for name, prof in (profiles or {}).items()]
    for name, eps, style in series:
        sp = np.concatenate([r["speed"][r["start_frame"] :] for r in eps])
        hw = np.concatenate([r["headway"][r["start_frame"] :] for r in eps])
        hw = hw[np.isfinite(hw)]
        kw = {"histtype": "step", "density": True, "label": name, "linewidth": 1.5, "linestyle": style}
        axes[0].hist(sp, bins=np.linspace(10, 35, 51), **kw)
        axes[1].hist(hw.clip(max=8), bins=np.linspace(0, 8, 41), **kw)
    axes[0].set_xlabel("ego speed (m/s)")
    axes[1].set_xlabel("time headway to the leader (s, clipped at 8)")
    for ax in axes:
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    fig.suptitle("closed loop: planner-driven frames (dashed: IDM/MOBIL profiles on the same episodes)")
    from trajhf_rl.evaluation.plots import save_figure

    return save_figure(fig, path)
