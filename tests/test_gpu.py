"""GPU readiness. The ``gpu`` tests run where CUDA exists and skip cleanly elsewhere; the bf16 path
is also exercised on the CPU (autocast supports bf16 there)."""

from pathlib import Path

import pytest
import torch

from tests.conftest import tiny_planner
from trajhf_rl.data.dataset import stack_scenes, write_dataset
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.modules.planner import load_planner
from trajhf_rl.training import pretrain as pretrain_module
from trajhf_rl.training.finetune import finetune
from trajhf_rl.training.reward_model import train_reward_model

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
    return pretrain_module


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, highway_scenes):
    out = tmp_path_factory.mktemp("gpu") / "ds"
    write_dataset(out, stack_scenes(highway_scenes[0], SceneSchema()), schema=SceneSchema(), meta={"source": "highway"})
    return out


def _planner(scenes, device):
    return tiny_planner(scenes, device=device)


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
    _recipe().pretrain([f"data={dataset}", f"out={tmp_path / 'bf16'}", "train.amp=bf16", *TINY])
    assert load_planner(tmp_path / "bf16" / "model").num_parameters() > 0


def test_cuda_device_is_refused_without_cuda(dataset, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("CUDA is present")
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        _recipe().pretrain([f"data={dataset}", f"out={tmp_path / 'x'}", "train.device=cuda", *TINY])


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
    _recipe().pretrain(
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


# --- finetuning and the reward model: the same recipes with device/amp from configuration ---


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, highway_scenes):
    """A tiny pretrained planner and a style dataset for the finetune and reward-model recipes."""
    root = tmp_path_factory.mktemp("gpu-ft")
    scenes = stack_scenes(highway_scenes[0], SceneSchema())
    write_dataset(root / "ds", scenes, schema=SceneSchema(), meta={"source": "highway", "style": "aggressive"})
    _planner(scenes, "cpu").save_pretrained(root / "pre")
    return root


def _ft_args(root, out, *extra):
    return [
        f"pretrained={root / 'pre'}",
        f"data={root / 'ds'}",
        f"out={out}",
        "online.iterations=2",
        "online.num_scenes=2",
        "online.group_size=4",
        "refresh.steps=2",
        "refresh.batch_size=4",
        "offline.steps=2",
        "offline.batch_size=4",
        "eval.every=2",
        "eval.k=2",
        "eval.max_scenes=4",
        "eval.test_max_scenes=4",
        "threads=1",
        "progress=false",
        *extra,
    ]


def _rm_args(root, out, *extra):
    return [
        f"planner={root / 'pre'}",
        f"dp={root / 'ds'}",
        f"out={out}",
        "reward_model.dim=16",
        "reward_model.heads=2",
        "reward_model.epochs=2",
        "autoencoder.epochs=2",
        "threads=1",
        "progress=false",
        *extra,
    ]


def test_policy_under_bf16_returns_float32_distribution(tiny_run):
    from trajhf_rl.data.dataset import SceneDataset
    from trajhf_rl.envs.denoising import DenoisingEnv, make_policy
    from trajhf_rl.envs.rewards import NegativeADEReward

    planner = load_planner(tiny_run / "pre")
    env = DenoisingEnv(
        planner, SceneDataset(tiny_run / "ds").split("train"), NegativeADEReward(), num_scenes=2, group_size=2
    )
    policy = make_policy(planner, env.cache, amp="bf16")
    td = policy(env.reset())
    assert td["loc"].dtype == torch.float32 and td["action_log_prob"].dtype == torch.float32
    ref = make_policy(planner, env.cache)(td.clone())
    assert (td["loc"] - ref["loc"]).abs().mean() < 0.05  # bf16 close to float32 on average (8-bit mantissa)


@pytest.mark.parametrize("objective", ["grpo", "dpo"])
def test_finetune_recipe_with_bf16_on_cpu(tiny_run, tmp_path, objective):
    s = finetune(_ft_args(tiny_run, tmp_path / objective, f"objective={objective}", "amp=bf16"))
    assert all(torch.isfinite(torch.tensor(v)) for k, v in s["after"].items() if k.endswith("min_ade"))


def test_reward_model_recipe_with_bf16_on_cpu(tiny_run, tmp_path):
    res = train_reward_model(_rm_args(tiny_run, tmp_path / "rm", "amp=bf16"))
    assert 0.0 <= res["test_accuracy"] <= 1.0


def test_bad_device_and_amp_values_are_refused(tiny_run, tmp_path):
    with pytest.raises(ValueError, match=r"amp=.fp8.: expected .none. \| .bf16."):
        finetune(_ft_args(tiny_run, tmp_path / "a", "amp=fp8"))
    with pytest.raises(ValueError, match=r"device='tpu': must be cpu, cuda, cuda:N or auto"):
        finetune(_ft_args(tiny_run, tmp_path / "b", "device=tpu"))
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA is not available"):
            train_reward_model(_rm_args(tiny_run, tmp_path / "c", "device=cuda"))


@pytest.mark.gpu
@cuda
def test_denoising_env_specs_on_cuda(tiny_run):
    from torchrl.envs.utils import check_env_specs

    from trajhf_rl.data.dataset import SceneDataset
    from trajhf_rl.envs.denoising import DenoisingEnv
    from trajhf_rl.envs.rewards import NegativeADEReward

    planner = load_planner(tiny_run / "pre").to("cuda")
    env = DenoisingEnv(
        planner, SceneDataset(tiny_run / "ds").split("train"), NegativeADEReward(), num_scenes=2, group_size=2
    )
    assert env.device.type == "cuda"
    check_env_specs(env)
    assert env.rollout(planner.T, break_when_any_done=False)["next", "reward"].is_cuda


@pytest.mark.gpu
@cuda
@pytest.mark.parametrize("objective", ["grpo", "ppo", "dpo", "sl"])
def test_reward_model_then_finetune_on_cuda_bf16(tiny_run, tmp_path, objective):
    train_reward_model(_rm_args(tiny_run, tmp_path / "rm", "device=cuda", "amp=bf16"))
    s = finetune(
        _ft_args(
            tiny_run,
            tmp_path / "ft",
            f"objective={objective}",
            "reward=rm",
            f"reward_model={tmp_path / 'rm' / 'model'}",
            "device=cuda",
            "amp=bf16",
        )
    )
    assert "test/min_ade" in s["after"]
    assert load_planner(tmp_path / "ft" / "model").num_parameters() > 0  # loads on the CPU
