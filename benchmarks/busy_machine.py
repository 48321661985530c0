"""Wall time of commands on an idle machine and beside one competing CPU-bound process.

A user's laptop or a CI runner is rarely idle: this runs each command twice, alone and with
``python -c "while True: pass"`` running beside it, and prints a Markdown table of the two wall
times and their ratio. On a machine with N cores one competitor takes 1/N of it: a command that
uses every core then has a fair slowdown of about N/(N-1) (2x on 2 cores), and a ratio far above
that means the command loses more than its share (docs/pipeline.md,
"How long the main job takes, and a busy machine").

Usage (each ``--cmd`` one shell command, run in the current folder; its output is discarded):
    python benchmarks/busy_machine.py \
        --cmd "trajhf-rl data highway --style aggressive --scenes 300 --workers 2 --out /tmp/bm-data" \
        --cmd "trajhf-rl train pretrain data=DIR out=/tmp/bm-pre train.steps=400" \
        [--clean /tmp/bm-data --clean /tmp/bm-pre] [--json FILE]

``--clean PATH`` is removed before every run (the commands' outputs, so each run starts fresh).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time


def timed(cmd: str, clean: list[str]) -> float:
    """Seconds one run of ``cmd`` takes (after removing the ``clean`` paths); fails loudly if it fails."""
    for p in clean:
        shutil.rmtree(p, ignore_errors=True)
    t = time.perf_counter()
    out = subprocess.run(cmd, shell=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if out.returncode != 0:
        raise SystemExit(f"busy_machine: `{cmd}` failed with exit code {out.returncode}:\n{out.stderr[-2000:]}")
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cmd", action="append", required=True, help="a shell command to time (repeatable)")
    ap.add_argument("--clean", action="append", default=[], help="a path removed before every run (repeatable)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    a = ap.parse_args()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    rows = []
    for cmd in a.cmd:
        idle = timed(cmd, a.clean)
        competitor = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            busy = timed(cmd, a.clean)
        finally:
            competitor.kill()
            competitor.wait()
        rows.append({"cmd": cmd, "idle_s": idle, "busy_s": busy, "ratio": busy / idle, "cores": cores})
    fair = cores / max(cores - 1, 1)
    sys.stdout.write(
        f"| command | idle s | busy s (one competing process) | busy / idle (fair share on {cores} cores: "
        f"{fair:.1f}x) |\n|---|---|---|---|\n"
    )
    for r in rows:
        sys.stdout.write(f"| `{r['cmd']}` | {r['idle_s']:.0f} | {r['busy_s']:.0f} | {r['ratio']:.2f}x |\n")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
