"""Time the README's main job on a clean clone and write its results-log page.

    python recipes/experiments/main_job.py [--repo .] [--work /tmp/main-job] [--style aggressive] \
        [--preset fast] [--compare OTHER/report/results.json] [--write docs/results/main_job.md]

Clones ``--repo`` (its committed HEAD) into ``--work``, runs ``bash scripts/main.sh`` there (a fresh
virtual environment: the install is part of the time), and reads the pipeline's stage lines
(``[pipeline] STAGE done in S s``) and its report. ``--compare`` checks the report's figures against
another run's ``results.json`` (e.g. the same settings on an earlier code version): every number equal,
or the ones that differ. The page names the date, the code version, the preset and the config hash.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from trajhf_rl.experiments.records import log_page
from trajhf_rl.training.state import flatten_config


def numbers(d: dict) -> dict:
    """The numeric leaves of a results dict, by dotted key (wall-clock timings left out)."""
    return {
        k: v
        for k, v in flatten_config(d).items()
        if isinstance(v, int | float) and not isinstance(v, bool) and not re.search(r"time|seconds|wall|_s$", k)
    }


def unlink_images(md: str) -> str:
    """The report's Markdown with its images named instead of linked (they stay in the run folder)."""
    return re.sub(r"!\[[^\]]*\]\(([^)]+)\)", r"`OUT/report/\1`", md)


def compare(mine: dict, other: dict) -> list[str]:
    """Markdown lines: whether every number of ``other`` is the same in ``mine``, else the differences."""
    a, b = numbers(mine), numbers(other)
    common = sorted(a.keys() & b.keys())
    differ = [k for k in common if a[k] != b[k]]
    lines = [f"- {len(common)} figures in both reports; {len(differ)} differ."]
    lines += [f"  - `{k}`: {b[k]!r} -> {a[k]!r}" for k in differ[:40]]
    only = sorted(a.keys() ^ b.keys())
    if only:
        lines.append(f"- in one report only: {', '.join(f'`{k}`' for k in only[:20])}")
    return lines


def compare_folders(
    new: Path, old: Path, write: str | None, versions: list[str] | None = None, ran: str | None = None
) -> dict:
    """A page comparing two pipeline folders' reports figure by figure (``--reports NEW OLD``)."""
    a, b = (json.loads((f / "report" / "results.json").read_text()) for f in (new, old))
    lines = compare(a, b)
    page = [
        f"New: `{new}`{f' (code {versions[0]})' if versions else ''}, its recorded config's hash above; old: "
        f"`{old}`{f' (code {versions[1]})' if versions else ''}. Every numeric figure of the old "
        "report against the new one (wall-clock timings left out):",
        "",
        *([f"Both ran `{ran}`.", ""] if ran else []),
        *lines,
        "",
    ]
    page = log_page(
        "The same pipeline run on two code versions",
        page,
        driver="recipes/experiments/main_job.py --reports",
        config=json.loads((new / "pipeline.json").read_text()),
    ).splitlines()
    text = "\n".join(page)
    if write:
        Path(write).write_text(text)
    sys.stdout.write(text)
    return {"differ": int(lines[0].split("; ")[1].split()[0])}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo", default=".")
    ap.add_argument("--work", default="/tmp/main-job")
    ap.add_argument("--style", default="aggressive")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--compare", default=None, help="another run's report/results.json to compare with")
    ap.add_argument("--write", default=None, help="write the results-log page here")
    ap.add_argument(
        "--reports",
        nargs=2,
        metavar=("NEW", "OLD"),
        default=None,
        help="only compare two finished pipeline folders (the same settings on two code versions)",
    )
    ap.add_argument("--versions", nargs=2, metavar=("NEW", "OLD"), default=None, help="the code versions of --reports")
    ap.add_argument("--ran", default=None, help="the command both --reports runs ran (for the page)")
    args = ap.parse_args(argv)
    if args.reports:
        return compare_folders(*map(Path, args.reports), args.write, args.versions, args.ran)
    work = Path(args.work)
    if work.exists():
        raise SystemExit(f"{work} exists: pick an empty --work folder (the job runs on a clean clone)")
    subprocess.run(["git", "clone", "-q", str(Path(args.repo).resolve()), str(work)], check=True)
    code = subprocess.run(["git", "log", "-1", "--format=%h"], cwd=work, capture_output=True, text=True).stdout.strip()
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "VENV", "OUT", "PYTHONPATH")}
    env.update(STYLE=args.style, PRESET=args.preset)
    t0 = time.perf_counter()
    run = subprocess.run(["bash", "scripts/main.sh"], cwd=work, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    (work / "main_job.log").write_text(run.stdout + run.stderr)
    if run.returncode != 0:
        raise SystemExit(f"the main job failed (exit {run.returncode}); its log: {work / 'main_job.log'}")
    out = work / "runs" / f"pipeline-{args.style}"
    stages = re.findall(r"^\[pipeline\] (\S+) done in ([\d.]+) s", run.stdout, re.M)
    res = json.loads((out / "report" / "results.json").read_text())
    cfg = json.loads((out / "pipeline.json").read_text())
    page = [
        f"`bash scripts/main.sh` on a clean clone, install included: **{wall / 60:.1f} min** ({wall:.0f} s).",
        "",
        "| stage | seconds |",
        "|---|---|",
        *(f"| {name} | {float(s):.0f} |" for name, s in stages),
        "",
        "## The report it printed",
        "",
        unlink_images((out / "report" / "results.md").read_text().strip()),
        "",
    ]
    if args.compare:
        other = json.loads(Path(args.compare).read_text())
        page += ["## Against the other run", "", f"`{args.compare}`:", "", *compare(res, other), ""]
    text = log_page(
        f"The main job ({args.style}, preset {args.preset})",
        [f"Config: the pipeline's recorded config (`pipeline.json`) of the run in `{out}`.", "", *page],
        driver="recipes/experiments/main_job.py",
        config=cfg,
        code=code,
    )
    if args.write:
        Path(args.write).write_text(text)
    sys.stdout.write(text)
    return {"wall_s": wall, "stages": dict(stages), "code": code}


if __name__ == "__main__":
    main()
