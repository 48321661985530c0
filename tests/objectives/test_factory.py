import pytest
import yaml

from tests.conftest import tiny_planner
from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.envs.denoising import make_policy
from trajhf_rl.envs.scene_cache import SceneCache
from trajhf_rl.objectives.factory import ObjectiveContext, make_objective
from trajhf_rl.training.recipes import recipes_dir


@pytest.fixture(scope="module")
def scenes(highway_scenes):
    return stack_scenes(highway_scenes[0], SceneSchema())[:4]


def _cfg(**grpo):
    cfg = yaml.safe_load((recipes_dir() / "finetune" / "config.yaml").read_text())
    cfg["grpo"].update(grpo)
    return cfg


@pytest.mark.parametrize("regularizer", ["bc", "kl", "fkl"])
def test_grpo_objective_carries_the_config(scenes, regularizer):
    """The grpo section's regulariser, alpha, std floor and rl_steps reach the loss and its estimator."""
    planner = tiny_planner(scenes)
    policy = make_policy(planner, SceneCache())
    cfg = _cfg(regularizer=regularizer, alpha=0.3, adv_std_floor=0.05, rl_steps=4)
    obj = make_objective("grpo", ObjectiveContext(cfg, planner, scenes, policy))
    assert obj.online and obj.loss.regularizer == regularizer and obj.loss.alpha == 0.3
    assert obj.estimator.std_floor == 0.05 and obj.estimator.rl_steps == 4
    cfg = _cfg(rl_steps=None)
    assert make_objective("grpo", ObjectiveContext(cfg, planner, scenes, policy)).estimator.rl_steps is None
