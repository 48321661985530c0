"""recipes/experiments/suite_round.py: which states and finetune arguments the third round is given, and resuming."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from . import load_driver


def _rounds_run(root: Path, style: str, seed: int) -> Path:
    """A fake experiment ``rl_rounds`` run: its model, two rounds' states and the base run's arguments."""
    run = root / style / "rl_rounds" / f"seed{seed}"
    (run / "model").mkdir(parents=True)
    (run / "model" / "config.json").write_text("{}")
    for r in (1, 2):
        (run / "rounds" / f"round{r}" / "states").mkdir(parents=True)
    args = ["style=aggressive", f"out={root}/x/rl_alone/seed{seed}", "threads=1", "progress=false", "grpo.alpha=0.4"]
    (run / "args.json").write_text(json.dumps({"after": {"args": args}}))
    return run


@pytest.fixture
def fakes(monkeypatch):
    """Record the collections and finetunes instead of running them."""
    import trajhf_rl.data.dataset as dataset
    from trajhf_rl import stages

    calls: dict[str, list] = {"collect": [], "train": []}

    def collect(out, checkpoint, episodes, **kw):
        calls["collect"].append({"out": Path(out), "checkpoint": Path(checkpoint), "episodes": episodes, **kw})
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / dataset.CARD).write_text("{}")

    def train(recipe, args):
        calls["train"].append((recipe, list(args)))
        ft = Path(next(a for a in args if a.startswith("out="))[4:])
        ft.mkdir(parents=True, exist_ok=True)
        (ft / "summary.json").write_text("{}")

    class Card:
        def __init__(self, path):
            self.card = {"hard_states": {"kept": 3, "collected": 7}, "closed_loop": {"pdms": 0.5}}

    monkeypatch.setattr(stages, "closed_loop_states_dataset", collect)
    monkeypatch.setattr(stages, "train", train)
    monkeypatch.setattr(dataset, "SceneDataset", Card)
    return calls


def test_round_collects_every_suite_and_trains_on_all_states(tmp_path, fakes):
    mod = load_driver("suite_round")
    run = _rounds_run(tmp_path / "runs", "aggressive", 0)
    out = tmp_path / "out"
    argv = ["--runs", str(tmp_path / "runs"), "--styles", "aggressive", "--seeds", "1", "--out", str(out)]
    res = mod.main([*argv, "--suites", "highway-dense", "merge", "--episodes", "5", "--threads", "2"])

    assert [c["suite"] for c in fakes["collect"]] == ["highway-dense", "merge"]
    for c in fakes["collect"]:
        assert c["checkpoint"] == run / "model" and c["episodes"] == 5 and c["hard"] == 0.15 and c["seed"] == 100_200
    ((recipe, args),) = fakes["train"]
    assert recipe == "finetune"
    here = out / "aggressive" / "seed0"
    assert f"out={here / 'finetune'}" in args and not any(a.startswith(f"out={tmp_path}/x") for a in args)
    extra = [a for a in args if a.startswith("online.extra_data=")]
    want = [
        run / "rounds/round1/states",
        run / "rounds/round2/states",
        here / "states-highway-dense",
        here / "states-merge",
    ]
    assert extra == [f"online.extra_data=[{','.join(str(p) for p in want)}]"]
    assert "online.extra_share=0.5" in args and "threads=2" in args and "threads=1" not in args
    assert {"safety.collision=2.0", "safety.ttc=1.0", "safety.drivable_area=1.0"} <= set(args)
    assert "grpo.alpha=0.4" in args  # the base run's own settings are kept
    assert res["runs"]["aggressive seed0"]["suites"]["merge"]["hard_states"]["kept"] == 3
    assert (out / "summary-aggressive.json").is_file()

    mod.main([*argv, "--suites", "highway-dense", "merge", "--episodes", "5"])  # resumed: nothing is redone
    assert len(fakes["collect"]) == 2 and len(fakes["train"]) == 1


def test_missing_rounds_run_names_the_folder(tmp_path, fakes):
    mod = load_driver("suite_round")
    with pytest.raises(FileNotFoundError, match="defensive/rl_rounds/seed0"):
        mod.main(["--runs", str(tmp_path), "--styles", "defensive", "--seeds", "1", "--out", str(tmp_path / "o")])
