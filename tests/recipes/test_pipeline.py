import json
from pathlib import Path

from trajhf_rl.training.recipes import load_recipe

REPO = Path(__file__).resolve().parents[2]

TINY = [
    "data.mixture_scenes=24",
    "data.style_scenes=40",
    "data.normal_scenes=16",
    "data.workers=1",
    "pretrain.steps=6",
    "mine.reject_below=0.0",
    "reward_model.epochs=1",
    "finetune.iterations=2",
    "finetune.num_scenes=2",
    "finetune.group_size=2",
    "finetune.refresh_steps=1",
    "evaluate.k=2",
    "evaluate.max_scenes=4",
    "threads=1",
]


def _recipe():
    return load_recipe("pipeline/pipeline")


def test_pipeline_end_to_end_and_resume(tmp_path):
    """The whole pipeline with tiny settings (about 15 s), then a rerun that redoes nothing."""
    out = tmp_path / "run"
    tiny = [*TINY, "pretrain.steps=6"]
    res = _recipe().main(["style=aggressive", f"out={out}", *tiny])
    assert set(res["splits"]) == {"aggressive", "normal"}
    for split in res["splits"].values():
        assert {"w/o FT", "DPGRPO"} <= set(split) and 0 <= split["DPGRPO"]["boe_oracle"] <= 1
        assert 0 <= split["DPGRPO"]["boe_rm_judge"] <= 1
    assert (out / "report" / "results.md").read_text().startswith("# TrajHF pipeline")
    again = _recipe().main(["style=aggressive", f"out={out}", *tiny])
    assert all(v == "kept" for v in again["stages"].values())
    assert json.loads((out / "report" / "results.json").read_text())["style"] == "aggressive"
