"""The closed-loop issue's targets checked against the experiment's closed-loop section.

`recipes/experiments/results.py` writes one JSON per style and suite (``OUT/closed_loop/STYLE/SUITE.json``:
every planner's episodes and the groups of seeds per row). This reads them back, takes the mean over
each row's seeds with a 95 % Student-t interval (the experiment's ``ci95``) and checks each target of
the closed-loop issue for the row's style (``closed_loop_styles.TARGETS``): a Markdown table per style
and suite, the row's figures beside the thresholds, met or not.

Usage:
    python recipes/experiments/closed_loop_targets.py --out-dir runs/experiments [--suites highway merge] \
        [--markdown docs/results/records/closed_loop_targets.md]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from trajhf_rl.experiments import ci95
from trajhf_rl.experiments.targets import TARGETS, check_targets, group_figures


def row_label(names: list[str]) -> str:
    """A group's shown name: the first planner's name without its seed suffix."""
    return names[0].rsplit(" seed", 1)[0] if " seed" in names[0] else names[0]


def targets_table(res: dict, style: str, ci95) -> list[str]:
    """Markdown rows: per finetuned group of ``res['groups']`` its baseline (w/o FT driven the same way), its
    seeds, figures and each of ``style``'s targets; the baselines' own groups (``wo_ft...``) are not rows."""
    targets = TARGETS.get(style)
    if not targets:
        raise SystemExit(f"no closed-loop targets for style {style!r} (known: {sorted(TARGETS)})")
    head = "| row | baseline | seeds | " + " | ".join(t[4] for t in targets) + " | all met |"
    lines = [head, "|" + "---|" * (len(targets) + 4)]
    oracle = (res.get("style") or {}).get("oracle") or {}
    for tag, names in res["groups"].items():
        if tag.startswith("wo_ft"):  # a baseline (w/o FT driven some way): the rows are checked against it
            continue
        base = (oracle.get(names[0]) or {}).get("baseline", "-")
        checks = check_targets(group_figures(res, names, ci95), style)
        cells = []
        for c in checks:
            if not c["measured"]:  # no oracle for this planner, or no value
                cells.append("- not measured")
                continue
            m, h = c["value"], c["ci95"]
            shown = f"{m:.3f}" if h != h or c["kind"] not in ("mean", "seeds", "interval") else f"{m:.3f} ± {h:.3f}"
            cells.append(f"{shown} {'met' if c['met'] else 'not met'}")
        ok = all(c["met"] for c in checks)
        lines.append(
            f"| {row_label(names)} | {base} | {len(names)} | " + " | ".join(cells) + f" | {'yes' if ok else 'no'} |"
        )
    return lines


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out-dir", required=True, help="the experiment's out folder (OUT/closed_loop/STYLE/SUITE.json)")
    ap.add_argument("--styles", nargs="+", default=["aggressive", "defensive"])
    ap.add_argument("--suites", nargs="+", default=["highway", "highway-dense", "merge"])
    ap.add_argument("--markdown", default=None, help="also write the tables to this Markdown file")
    args = ap.parse_args(argv)
    md: list[str] = []
    for style in args.styles:
        for suite in args.suites:
            f = Path(args.out_dir) / "closed_loop" / style / f"{suite}.json"
            if not f.is_file():
                print(f"[targets] {f}: not run (the experiment's closed_loop.suites)", file=sys.stderr)
                continue
            res = json.loads(f.read_text())
            code = res.get("record", {}).get("code", "?")
            md += [
                f"### {style}, {suite} ({res['episodes']} episodes of {res['duration_s']:g} s per planner, code "
                f"`{code}`)",
                "",
                *targets_table(res, style, ci95),
                "",
            ]
    text = "\n".join(md)
    print(text)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(text + "\n")
    return text


if __name__ == "__main__":
    main()
