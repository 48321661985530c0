"""Closed-loop evaluation of planners: seeded episodes, PDMS-style scores, a table and plots.

Example:
    >>> res = evaluate_closed_loop("runs/pretrain/model", episodes=50)  # doctest: +SKIP
    >>> res["summary"]["pdms"], res["summary"]["mean_speed"]  # doctest: +SKIP
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from trajhf_rl.evaluation.pdms import summarize

_WORKER: dict = {}


def _init(checkpoint: str, suite: str, replan_hz: float, duration_s: float, threads: int) -> None:
    import torch

    from trajhf_rl.envs.closed_loop import ClosedLoopDriving
    from trajhf_rl.modules.planner import load_planner

    torch.set_num_threads(threads)
    planner = load_planner(checkpoint)
    _WORKER["planner"] = planner
    _WORKER["env"] = ClosedLoopDriving(planner.schema, suite, replan_hz=replan_hz, duration_s=duration_s)


def _episode(args: tuple[int, int]):
    from trajhf_rl.envs.closed_loop import drive_episode

    seed, k = args
    return drive_episode(_WORKER["planner"], _WORKER["env"], seed, k=k)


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
) -> dict:
    """Drive ``episodes`` seeded episodes (seeds ``seed .. seed + episodes - 1``) with a planner checkpoint.

    Returns ``{"summary": summarize(logs), "logs": [EpisodeLog], ...settings}``. Episodes run in
    ``workers`` processes (each loads the checkpoint); results do not depend on the worker count.
    """
    init = (str(checkpoint), suite, float(replan_hz), float(duration_s), 1)
    tasks = [(seed + i, k) for i in range(episodes)]
    bar = tqdm(total=episodes, desc=f"closed loop {name or Path(checkpoint).parent.name}", disable=not progress)
    logs = []
    if workers <= 1:
        _init(*init)
        for t in tasks:
            logs.append(_episode(t))
            bar.update(1)
    else:
        with ProcessPoolExecutor(workers, initializer=_init, initargs=init) as ex:
            for log in ex.map(_episode, tasks):
                logs.append(log)
                bar.update(1)
    bar.close()
    return {
        "checkpoint": str(checkpoint),
        "suite": suite,
        "replan_hz": replan_hz,
        "duration_s": duration_s,
        "seed": seed,
        "k": k,
        "summary": summarize(logs),
        "logs": logs,
    }


COLUMNS = (
    ("PDMS", "pdms"),
    ("NC", "nc"),
    ("DAC", "dac"),
    ("EP", "ep"),
    ("TTC", "ttc"),
    ("C", "c"),
    ("collision rate", "collision_rate"),
    ("mean speed (m/s)", "mean_speed"),
    ("headway median [IQR] (s)", None),
    ("headway < 1 s", "headway_share_under_1s"),
)


def closed_loop_table(results: dict[str, dict]) -> str:
    """A Markdown table of ``{name: summary}``, PDMS with its 95 % interval."""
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
            else:
                cells.append(f"{s[key]:.3f}")
        lines.append(f"| {name} | {s['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def save_closed_loop_plot(runs: dict[str, list], path: str | os.PathLike) -> Path:
    """Speed and time-headway distributions of the planner-driven frames, one line per planner."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, logs in runs.items():
        sp = np.concatenate([lg.ego[lg.start_frame :, 3] for lg in logs])
        hw = np.concatenate([lg.headway[lg.start_frame :] for lg in logs])
        hw = hw[np.isfinite(hw)]
        axes[0].hist(sp, bins=np.linspace(10, 35, 51), histtype="step", density=True, label=name, linewidth=1.5)
        axes[1].hist(
            hw.clip(max=8), bins=np.linspace(0, 8, 41), histtype="step", density=True, label=name, linewidth=1.5
        )
    axes[0].set_xlabel("ego speed (m/s)")
    axes[1].set_xlabel("time headway to the leader (s, clipped at 8)")
    for ax in axes:
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    fig.suptitle("closed loop: planner-driven frames")
    from trajhf_rl.evaluation.plots import save_figure

    return save_figure(fig, path)
