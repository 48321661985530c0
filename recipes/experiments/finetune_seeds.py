"""DPGRPO finetuning over several seeds: before/after figures with 95 % intervals.

    python recipes/experiments/finetune_seeds.py pretrained=DIR data=DIR out=runs/grpo-exp [seeds=3] [parallel=2] \
        [k=v ...]

Every other ``key=value`` goes to ``recipes/finetune/finetune.py``. Each seed runs in its own
process (one torch thread each, ``parallel`` at a time) into ``OUT/seed<i>``; finished seeds are
not rerun. Prints a Markdown table and writes ``OUT/results.json``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from trajhf_rl.experiments import ci95

RECIPE = Path(__file__).resolve().parents[1] / "finetune" / "finetune.py"
METRICS = ("test/reward_mean", "test/min_ade", "test/min_fde", "test/mean_ade", "test/em_ade")


def main(argv: list[str] | None = None) -> dict:
    args = sys.argv[1:] if argv is None else argv
    opts = dict(a.split("=", 1) for a in args)
    out = Path(opts.pop("out", "runs/grpo-experiment"))
    seeds = int(opts.pop("seeds", 3))
    parallel = int(opts.pop("parallel", 2))
    passthrough = [f"{k}={v}" for k, v in opts.items()]
    todo = [s for s in range(seeds) if not (out / f"seed{s}" / "summary.json").exists()]
    running: list[subprocess.Popen] = []
    for s in todo:
        while len(running) >= parallel:
            running.pop(0).wait()
        cmd = [
            sys.executable,
            str(RECIPE),
            f"out={out / f'seed{s}'}",
            f"seed={s}",
            "threads=1",
            "progress=false",
            *passthrough,
        ]
        (out / f"seed{s}").mkdir(parents=True, exist_ok=True)
        log = open(out / f"seed{s}" / "stdout.log", "w")  # noqa: SIM115 (closed with the process)
        running.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))
    for p in running:
        p.wait()
    rows = {}
    for s in range(seeds):
        f = out / f"seed{s}" / "summary.json"
        if not f.exists():
            raise RuntimeError(f"seed {s} did not finish: see {out / f'seed{s}' / 'stdout.log'}")
        rows[s] = json.loads(f.read_text())
    res: dict = {"seeds": seeds, "args": passthrough, "metrics": {}}
    print(f"| metric ({seeds} seeds, mean ± 95% CI) | before (pretrained) | after (DPGRPO) | change |")
    print("|---|---|---|---|")
    for m in METRICS:
        b = [rows[s]["before"][m] for s in rows]
        a = [rows[s]["after"][m] for s in rows]
        d = (
            [y / x - 1 for x, y in zip(b, a, strict=True)]
            if m != "test/reward_mean"
            else [y - x for x, y in zip(b, a, strict=True)]
        )
        (bm, bc), (am, ac), (dm, dc) = ci95(b), ci95(a), ci95(d)
        res["metrics"][m] = {
            "before": b,
            "after": a,
            "before_mean": bm,
            "before_ci": bc,
            "after_mean": am,
            "after_ci": ac,
            "change_mean": dm,
            "change_ci": dc,
        }
        change = f"{dm:+.3f} ± {dc:.3f}" if m == "test/reward_mean" else f"{100 * dm:+.1f} % ± {100 * dc:.1f}"
        print(f"| {m} | {bm:.3f} ± {bc:.3f} | {am:.3f} ± {ac:.3f} | {change} |")
    from trajhf_rl import jsonio

    (out / "results.json").write_text(jsonio.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    from trajhf_rl.training.entrypoints import run_script

    run_script(main)
