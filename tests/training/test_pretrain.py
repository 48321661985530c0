import json
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from trajhf_rl.data.dataset import stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.training import pretrain as pretrain_module

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "pretrain" / "pretrain.py"
TINY = [
    "model.dim=16",
    "model.depth=1",
    "model.heads=2",
    "train.batch_size=4",
    "eval.every=10",
    "eval.k=2",
    "eval.max_scenes=4",
    "checkpoint.every=3",
    "progress=false",
    "train.num_threads=1",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, highway_scenes):
    out = tmp_path_factory.mktemp("d") / "ds"
    scenes, meta = highway_scenes
    write_dataset(out, stack_scenes(scenes, SceneSchema()), schema=SceneSchema(), meta={**meta, "source": "highway"})
    return out


def _load_recipe():
    return pretrain_module


@pytest.mark.parametrize("head", ["diffusion", "regression"])
def test_recipe_runs_and_exports(dataset, tmp_path, head):
    out = tmp_path / head
    summary = _load_recipe().pretrain([f"data={dataset}", f"out={out}", "train.steps=12", f"model.head={head}", *TINY])
    assert (out / "model" / "model.safetensors").is_file() and (out / "model" / "config.json").is_file()
    assert summary["steps"] == 12
    assert (out / "logs" / "scalars" / "train" / "loss.csv").read_text().count("\n") == 12
    key = "eval/min_ade" if head == "diffusion" else "eval/ade"
    assert key in summary


def test_killed_run_resumes_to_the_same_result(dataset, tmp_path, run_and_kill):
    args = [f"data={dataset}", "train.steps=60", *TINY]
    killed = tmp_path / "killed"
    assert run_and_kill([sys.executable, str(RECIPE), f"out={killed}", *args], killed / "ckpt" / "last.pt")
    assert not (killed / "summary.json").exists(), "the run finished before it could be killed"
    recipe = _load_recipe()
    recipe.pretrain([f"out={killed}", *args])  # the same command again: resumes
    straight = tmp_path / "straight"
    recipe.pretrain([f"out={straight}", *args])
    a = load_file(str(killed / "model" / "model.safetensors"))
    b = load_file(str(straight / "model" / "model.safetensors"))
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    rows = (killed / "logs" / "scalars" / "train" / "loss.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 61))  # no step logged twice
    assert json.loads((killed / "summary.json").read_text())["steps"] == 60
