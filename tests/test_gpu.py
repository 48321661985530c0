"""GPU readiness. The ``gpu`` tests run where CUDA exists and skip cleanly elsewhere; the bf16 path
is also exercised on the CPU (autocast supports bf16 there)."""

from pathlib import Path

import pytest
import torch

from trajhf_rl.data.dataset import stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.diffusion.actions import ActionNormalizer, trajectory_to_actions
from trajhf_rl.modules.denoiser import DenoiserConfig
from trajhf_rl.modules.encoders import EncoderConfig
from trajhf_rl.modules.planner import DiffusionPlanner, PlannerConfig, load_planner
from trajhf_rl.training.recipes import load_recipe

REPO = Path(__file__).resolve().parents[1]
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
TINY = [
    "model.dim=16",
    "model.depth=1",
    "model.heads=2",
    "train.batch_size=4",
    "train.steps=4",
    "eval.every=4",
    "eval.k=2",
    "eval.max_scenes=4",
    "checkpoint.every=2",
    "progress=false",
    "train.num_threads=1",
]


def _recipe():
    return load_recipe("pretrain/pretrain")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, highway_scenes):
    out = tmp_path_factory.mktemp("gpu") / "ds"
    write_dataset(out, stack_scenes(highway_scenes[0], SceneSchema()), schema=SceneSchema(), meta={"source": "highway"})
    return out


def _planner(scenes, device):
    torch.manual_seed(0)
    cfg = PlannerConfig(encoder=EncoderConfig(dim=16), denoiser=DenoiserConfig(dim=16, depth=1, heads=2))
    norm = ActionNormalizer.fit(trajectory_to_actions(scenes["future"]))
    return DiffusionPlanner(cfg, SceneSchema(), norm).to(device)


def test_bf16_autocast_keeps_losses_and_log_probs_float32(highway_scenes):
    scenes = stack_scenes(highway_scenes[0], SceneSchema())[:4]
    p = _planner(scenes, "cpu")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = p.eps_loss(scenes, generator=torch.Generator().manual_seed(0))
        cond = p.encode(scenes)
        mean, std = p.step_distribution(torch.randn(4, 2, 8, 2), torch.full((4, 2), 5), cond, 0.1)
    assert loss.dtype == torch.float32 and mean.dtype == torch.float32 and std.dtype == torch.float32
    ref = p.eps_loss(scenes, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(loss, ref, rtol=0.1, atol=0.05)


def test_pretrain_recipe_with_bf16_on_cpu(dataset, tmp_path):
    _recipe().main([f"data={dataset}", f"out={tmp_path / 'bf16'}", "train.amp=bf16", *TINY])
    assert load_planner(tmp_path / "bf16" / "model").num_parameters() > 0


def test_cuda_device_is_refused_without_cuda(dataset, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("CUDA is present")
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        _recipe().main([f"data={dataset}", f"out={tmp_path / 'x'}", "train.device=cuda", *TINY])


@pytest.mark.gpu
@cuda
def test_planner_samples_on_cuda(highway_scenes):
    scenes = stack_scenes(highway_scenes[0], SceneSchema())[:4].to("cuda")
    p = _planner(scenes.cpu(), "cuda")
    out = p.sample(scenes, 4, generator=torch.Generator(device="cuda").manual_seed(0))
    assert out["samples"].is_cuda and out["samples"].shape == (4, 4, 8, 3)


@pytest.mark.gpu
@cuda
def test_pretrain_recipe_on_cuda_bf16_compiled(dataset, tmp_path):
    _recipe().main(
        [
            f"data={dataset}",
            f"out={tmp_path / 'cuda'}",
            "train.device=cuda",
            "train.amp=bf16",
            "model.compile=true",
            *TINY,
        ]
    )
    assert load_planner(tmp_path / "cuda" / "model").num_parameters() > 0
