import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from tests.conftest import tiny_planner

from trajhf_rl.data.dataset import stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.modules.planner import load_planner
from trajhf_rl.training.distributed import (
    DistInfo,
    DistributedConfigError,
    check_divisible,
    init_distributed,
    shard_batch,
)

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "pretrain" / "pretrain.py"
TINY = [
    "model.dim=16",
    "model.depth=1",
    "model.heads=2",
    "train.batch_size=8",
    "train.steps=40",
    "eval.every=1000",
    "eval.k=2",
    "eval.max_scenes=4",
    "checkpoint.every=10",
    "progress=false",
    "train.num_threads=1",
]
TORCHRUN = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, highway_scenes):
    out = tmp_path_factory.mktemp("ddp") / "ds"
    write_dataset(out, stack_scenes(highway_scenes[0], SceneSchema()), schema=SceneSchema(), meta={"source": "highway"})
    return out


def _losses(run: Path) -> list[float]:
    return [float(r.split(",")[1]) for r in (run / "logs" / "scalars" / "train" / "loss.csv").read_text().split()]


def test_two_process_gloo_matches_single_process(dataset, tmp_path):
    ddp, single = tmp_path / "ddp", tmp_path / "single"
    r = subprocess.run(
        [
            TORCHRUN,
            "--nproc_per_node",
            "2",
            "--master_port",
            "29533",
            str(RECIPE),
            f"data={dataset}",
            f"out={ddp}",
            *TINY,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run(
        [sys.executable, str(RECIPE), f"data={dataset}", f"out={single}", *TINY],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = _losses(ddp), _losses(single)
    assert len(a) == len(b) == 40
    tail_a, tail_b = sum(a[-10:]) / 10, sum(b[-10:]) / 10
    assert abs(tail_a - tail_b) / tail_b < 0.35  # the same global batch: the same curve within noise
    assert tail_a < 0.8 * sum(a[:5]) / 5  # and it does learn
    files = sorted(p.name for p in (ddp / "ckpt").iterdir())
    assert files == ["last.pt"]  # one checkpoint, written by rank 0
    planner = load_planner(ddp / "model")  # loadable by a single-process run
    assert planner.num_parameters() > 0


def test_world_size_must_divide_the_batch(dataset, tmp_path):
    r = subprocess.run(
        [
            TORCHRUN,
            "--nproc_per_node",
            "2",
            "--master_port",
            "29534",
            str(RECIPE),
            f"data={dataset}",
            f"out={tmp_path / 'x'}",
            *TINY,
            "train.batch_size=7",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode != 0 and "not divisible by the world size 2" in (r.stderr + r.stdout)


def test_missing_rendezvous_is_a_clear_error(monkeypatch):
    for k in ("MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(DistributedConfigError, match="launch with torchrun"):
        init_distributed()


def test_rendezvous_times_out(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", "29551")
    with pytest.raises(DistributedConfigError, match="could not join the process group"):
        init_distributed("gloo", timeout_s=3)  # the second process never comes


def test_shards():
    import torch

    info = DistInfo(rank=1, world_size=2)
    assert shard_batch(torch.arange(8), info).tolist() == [4, 5, 6, 7]
    with pytest.raises(DistributedConfigError, match="not divisible"):
        shard_batch(torch.arange(7), info)
    with pytest.raises(DistributedConfigError, match="train.batch_size 9"):
        check_divisible(9, info)


def test_two_process_reward_model_and_finetuning(dataset, tmp_path):
    """The reward-model and finetune recipes run under torchrun too; rank 0 writes the one output."""

    from trajhf_rl.data.dataset import SceneDataset
    from trajhf_rl.modules.reward_model import load_reward_model

    scenes = SceneDataset(dataset).split("train")[:]
    tiny_planner(scenes).save_pretrained(tmp_path / "pre")
    rm_recipe = REPO / "recipes" / "reward_model" / "train.py"
    r = subprocess.run(
        [
            TORCHRUN,
            "--nproc_per_node",
            "2",
            "--master_port",
            "29535",
            str(rm_recipe),
            f"planner={tmp_path / 'pre'}",
            f"dp={dataset}",
            f"out={tmp_path / 'rm'}",
            "reward_model.dim=16",
            "reward_model.heads=2",
            "reward_model.epochs=2",
            "reward_model.batch_size=8",
            "autoencoder.epochs=2",
            "threads=1",
            "progress=false",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert load_reward_model(tmp_path / "rm" / "model") is not None
    ft_recipe = REPO / "recipes" / "finetune" / "finetune.py"
    r = subprocess.run(
        [
            TORCHRUN,
            "--nproc_per_node",
            "2",
            "--master_port",
            "29536",
            str(ft_recipe),
            f"pretrained={tmp_path / 'pre'}",
            f"data={dataset}",
            f"out={tmp_path / 'ft'}",
            "reward=rm",
            f"reward_model={tmp_path / 'rm' / 'model'}",
            "online.iterations=2",
            "online.num_scenes=2",
            "online.group_size=4",
            "refresh.steps=2",
            "refresh.batch_size=4",
            "eval.every=2",
            "eval.k=2",
            "eval.max_scenes=4",
            "eval.test_max_scenes=4",
            "threads=1",
            "progress=false",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in (tmp_path / "ft" / "ckpt").iterdir()) == ["last.pt"]
    assert load_planner(tmp_path / "ft" / "model").num_parameters() > 0
