import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
NGSIM_DIR = Path(os.environ.get("TRAJHF_NGSIM_DIR", REPO.parent / "shared" / "data" / "ngsim-commonroad"))


@pytest.fixture(scope="session")
def ngsim_dir() -> Path:
    if not NGSIM_DIR.is_dir():
        pytest.skip(f"NGSIM CommonRoad files not found at {NGSIM_DIR}")
    return NGSIM_DIR


@pytest.fixture(scope="session")
def highway_scenes():
    """A small deterministic highway dataset (numpy scene dicts), shared by several tests."""
    from trajhf_rl.data.highway import generate_highway
    from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile

    scenes, meta = generate_highway(
        [(StyleProfile.load("normal"), 1.0)], ScenarioSuite.load("highway"), 16, seed=3, progress=False
    )
    return scenes, meta


@pytest.fixture()
def run_and_kill():
    """Start a command, kill -9 it as soon as ``path`` exists; return True if it was killed before finishing."""
    import subprocess
    import time

    def run(cmd: list[str], path: Path, timeout: float = 180.0) -> bool:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + timeout
        while not path.exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.01)
        finished = proc.poll() is not None
        proc.kill()
        proc.wait()
        return path.exists() and not finished

    return run


def tiny_planner(scenes=None, *, seed: int = 0, normalizer=None, device: str = "cpu"):
    """The small diffusion planner the tests share (width 16, one denoiser block), seeded; its action
    normaliser is fit on ``scenes``' futures (or ``normalizer``). ``from tests.conftest import tiny_planner``."""
    from trajhf_rl.data.schema import SceneSchema
    from trajhf_rl.diffusion.actions import ActionNormalizer, trajectory_to_actions
    from trajhf_rl.modules.denoiser import DenoiserConfig
    from trajhf_rl.modules.encoders import EncoderConfig
    from trajhf_rl.modules.planner import DiffusionPlanner, PlannerConfig

    torch.manual_seed(seed)
    cfg = PlannerConfig(encoder=EncoderConfig(dim=16), denoiser=DenoiserConfig(dim=16, depth=1, heads=2))
    norm = normalizer if normalizer is not None else ActionNormalizer.fit(trajectory_to_actions(scenes["future"]))
    return DiffusionPlanner(cfg, SceneSchema(), norm).to(device)


def write_tiny_run(root, highway_scenes):
    """A folder with a tiny scene dataset (``root/ds``) and a tiny pretrained planner on it
    (``root/pre``), for the tests that finetune or run the examples; returns ``root``."""
    from trajhf_rl.data.dataset import stack_scenes, write_dataset
    from trajhf_rl.data.schema import SceneSchema

    scenes = stack_scenes(highway_scenes[0], SceneSchema())
    write_dataset(root / "ds", scenes, schema=SceneSchema(), meta={"source": "highway"})
    tiny_planner(scenes).save_pretrained(root / "pre")
    return root


# a whole pipeline run in about a minute: every stage at its smallest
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
    "finetune.regularizer_scenes=2",
    "evaluate.k=2",
    "evaluate.max_scenes=4",
    "safety_rounds.rounds=1",
    "safety_rounds.episodes=1",
    "safety_rounds.duration_s=1.0",
    "safety_rounds.keep_passing=1.0",
    "safety_rounds.workers=1",
    "closed_loop.episodes=2",
    "closed_loop.duration_s=1.0",
    "closed_loop.workers=1",
    "threads=1",
]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> tuple[Path, dict]:
    """One whole pipeline run with TINY settings (the defaults otherwise: parallel=true), shared by the
    tests that only read it (the pipeline's and the experiments'): (its folder, its result)."""
    from trajhf_rl.pipeline import run_pipeline

    out = tmp_path_factory.mktemp("pipeline") / "run"
    return out, run_pipeline(["style=aggressive", f"out={out}", *TINY])
