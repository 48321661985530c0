"""A third safety round on other suites' states: the experiment's rounds planners, hardened on the
roads they were not trained on (docs/safety.md, "A round on the other suites").

The safety rounds (:func:`trajhf_rl.stages.safety_rounds`) collect their hard states on one suite,
``highway`` in the experiment. For every style and seed this script takes the experiment's
``rl_rounds`` run (``RUNS/STYLE/rl_rounds/seedN``: two rounds on ``highway``), drives its planner
in ``--episodes`` closed-loop episodes on each of ``--suites`` and keeps the hard states
(:func:`trajhf_rl.stages.closed_loop_states_dataset` with ``hard=--keep-passing``, episode seeds
``--seed ..``, apart from the evaluation's 0-49 and the rounds' 100000-100199), then finetunes
once more from the pretrained planner with the run's finetune arguments, the rounds' safety terms
and the hard states of both highway rounds and of every suite here as extra RL scenes at
``--share`` of each batch: the third round of the rounds, collected on other roads. Finished
steps are kept (re-running resumes); seeds run in order.

Usage:
    python recipes/experiments/suite_round.py --runs runs/exp-c3021d5/runs --styles aggressive \
        --suites highway-dense merge --episodes 50 --out runs/suite-round
    trajhf-rl eval closed-loop --suite merge --checkpoint "w/o FT=runs/pipeline-aggressive/pretrain/model" \
        --planner "suite round seed0=aggressive=runs/suite-round/aggressive/seed0/finetune/model" ...
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from trajhf_rl import jsonio, stages


def one_seed(args: argparse.Namespace, run: Path, here: Path, fa: list[str], rounds: list[Path]) -> dict:
    """Collect the hard states of ``run``'s planner on every suite, then finetune with them and the
    highway rounds' states; steps whose outputs exist are not redone."""
    from trajhf_rl.data.dataset import CARD, SceneDataset

    t = time.perf_counter()
    states, cards = list(rounds), {}
    for suite in args.suites:
        st = here / f"states-{suite}"
        if not (st / CARD).is_file():
            stages.closed_loop_states_dataset(
                st,
                run / "model",
                args.episodes,
                seed=args.seed,
                suite=suite,
                workers=args.workers,
                progress=False,
                overwrite=st.exists(),
                hard=args.keep_passing,
            )
        states.append(st)
        card = SceneDataset(st).card
        cards[suite] = {"hard_states": card.get("hard_states"), "collecting_closed_loop": card.get("closed_loop")}
    ft = here / "finetune"
    if not (ft / "summary.json").is_file():
        stages.train(
            "finetune",
            [
                *fa,
                f"out={ft}",
                f"online.extra_data=[{','.join(str(p) for p in states)}]",
                f"online.extra_share={args.share}",
                *(f"safety.{name}={w}" for name, w in stages.SAFETY_WEIGHTS.items()),
            ],
        )
    return {
        "model": str(ft / "model"),
        "collected_with": str(run / "model"),
        "extra_data": [str(p) for p in states],
        "suites": cards,
        "seconds": time.perf_counter() - t,
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", required=True, help="the experiment's runs folder: RUNS/STYLE/rl_rounds/seedN")
    ap.add_argument("--styles", nargs="+", default=["aggressive", "defensive"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--suites", nargs="+", default=["highway-dense", "merge"])
    ap.add_argument("--episodes", type=int, default=50, help="closed-loop episodes per suite")
    ap.add_argument("--seed", type=int, default=100_200, help="first episode seed of every suite")
    ap.add_argument("--keep-passing", type=float, default=0.15)
    ap.add_argument("--share", type=float, default=0.5, help="share of every RL batch from the hard states")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    from trajhf_rl.experiments import code_version

    out = Path(args.out)
    code = code_version()  # the experiment's: the last commit of src/recipes/envs
    summary: dict = {"code": code, "settings": vars(args), "weights": stages.SAFETY_WEIGHTS, "runs": {}}
    for seed in range(args.seeds):
        for style in args.styles:
            run = Path(args.runs) / style / "rl_rounds" / f"seed{seed}"
            rounds = sorted((run / "rounds").glob("round*/states"), key=lambda p: int(p.parent.name[5:]))
            if not (run / "model" / "config.json").is_file() or not rounds:
                raise FileNotFoundError(f"{run}: no safety-rounds run (recipes/experiments/results.py writes it)")
            base = json.loads((run / "args.json").read_text())["after"]["args"]
            fa = stages.round_finetune_args(base, args.threads)
            here = out / style / f"seed{seed}"
            record = here / "record.json"  # a finished seed's record (kept, so a resumed run reports it as run)
            if record.is_file():
                res = json.loads(record.read_text())
            else:
                res = one_seed(args, run, here, fa, rounds)
                record.write_text(jsonio.dumps(res, indent=2))
            summary["runs"][f"{style} seed{seed}"] = res
            print(
                f"{style} seed{seed}: {res['model']} ({res['seconds'] / 60:.1f} min; hard states kept "
                + ", ".join(
                    f"{s} {c['hard_states']['kept']}/{c['hard_states']['collected']}" for s, c in res["suites"].items()
                )
                + ")",
                flush=True,
            )
    out.mkdir(parents=True, exist_ok=True)
    both = sorted(args.styles) == ["aggressive", "defensive"]
    name = "summary.json" if both else f"summary-{'-'.join(args.styles)}.json"
    (out / name).write_text(jsonio.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
