import pytest
import torch

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.objectives.ppo import PPOWithReferenceKL, make_critic
from trajhf_rl.training.state import make_optimizer, unique_parameters

from .test_grpo import collect, setup


@pytest.fixture(scope="module")
def scenes(highway_scenes):
    return stack_scenes(highway_scenes[0], SceneSchema())[:4]


def run(scenes, kl_coef, iters=20):
    planner, env, policy, _ = setup(scenes, alpha=0.0)
    critic = make_critic(policy)
    loss = PPOWithReferenceKL(policy, critic, kl_coef=kl_coef)
    ref0 = loss.ref_params.clone()
    opt = make_optimizer(list(planner.parameters()) + list(critic.parameters()), lr=3e-3)
    rewards, kls = [], []
    for batch in collect(env, policy, iters):
        loss.compute_advantage(batch)
        out = loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()
        rewards.append(batch["next", "reward"][:, -1].mean().item())
        kls.append(out["kl_ref"].item())
    return rewards, kls, out, loss, ref0


def test_ppo_raises_known_reward_with_gae_and_critic(scenes):
    rewards, _, out, loss, ref0 = run(scenes, kl_coef=0.0)
    assert {"loss_objective", "loss_critic", "loss_kl_ref", "clip_fraction", "kl_ref"} <= set(out.keys())
    assert sum(rewards[-5:]) / 5 > sum(rewards[:5]) / 5 + 1.0
    assert (loss.ref_params == ref0).all()


def test_ppo_kl_penalty_keeps_policy_near_reference(scenes):
    _, kl_free, _, _, _ = run(scenes, kl_coef=0.0, iters=12)
    _, kl_pen, _, _, _ = run(scenes, kl_coef=5.0, iters=12)
    assert sum(kl_pen[-4:]) < 0.5 * sum(kl_free[-4:])


def test_critic_holds_only_the_value_head(scenes):
    """The critic reads the policy's conditions but owns none of the planner's parameters, so the
    PPO optimiser (planner + critic) steps every parameter exactly once."""
    planner, _, policy, _ = setup(scenes, alpha=0.0)
    critic = make_critic(policy)
    planner_ids = {id(p) for p in planner.parameters()}
    assert not planner_ids & {id(p) for p in critic.parameters()}
    params = unique_parameters(list(planner.parameters()) + list(critic.parameters()))
    assert len(params) == len(planner_ids) + len(list(critic.parameters()))


def test_optimizer_refuses_a_parameter_twice():
    lin = torch.nn.Linear(3, 1)
    with pytest.raises(ValueError, match="more than once"):
        make_optimizer([*lin.parameters(), lin.weight], lr=1e-3)


def test_ppo_set_keys_and_value_estimator_reach_the_wrapped_loss(scenes):
    from torchrl.objectives.utils import ValueEstimators
    from torchrl.objectives.value import TD0Estimator

    _, _, policy, _ = setup(scenes, alpha=0.0)
    loss = PPOWithReferenceKL(policy, make_critic(policy))
    loss.set_keys(advantage="adv2", value_target="vt2")
    assert loss.ppo.tensor_keys.advantage == "adv2" and loss.gae.tensor_keys.value_target == "vt2"
    assert loss.tensor_keys.advantage == "adv2"
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    assert isinstance(loss.value_estimator, TD0Estimator) and loss.gae is loss.value_estimator
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(bogus="x")
