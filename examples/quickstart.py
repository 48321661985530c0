"""Quickstart: compose the denoising env, the policy, a TorchRL collector, a reward and the DPGRPO loss.

    python examples/quickstart.py PLANNER_DIR DATASET_DIR [iterations]

(the README's Python quickstart; a pipeline folder gives both: ``runs/pipeline-aggressive/pretrain/model``
and ``runs/pipeline-aggressive/dp``).
"""

import sys

import torch

from trajhf_rl import (
    DenoisingEnv,
    DPGRPOLoss,
    NegativeADEReward,
    SceneCache,
    SceneDataset,
    load_planner,
    make_collector,
    make_policy,
)

planner = load_planner(sys.argv[1])  # a pretrained diffusion planner
iterations = int(sys.argv[3]) if len(sys.argv) > 3 else 2
scenes = SceneDataset(sys.argv[2]).split("train")
cache = SceneCache(store=scenes)  # scene conditions encoded once, shared by env and policy
env = DenoisingEnv(planner, scenes, NegativeADEReward(), num_scenes=4, group_size=4, cache=cache)
policy = make_policy(planner, cache, std_floor=0.1, spec=env.action_spec)  # a ProbabilisticActor
loss = DPGRPOLoss(policy, alpha=0.4)  # the reference = a frozen copy of the weights now
loss.make_value_estimator(gamma=0.6)  # group-relative advantage with the denoising discount
optim = torch.optim.Adam(loss.parameters(), lr=1e-4)
for i, batch in enumerate(make_collector(env, policy, iterations)):  # [scenes x group, T] chains
    loss.value_estimator(batch)
    out = loss(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    optim.zero_grad()
    total.backward()
    optim.step()
    print(f"iteration {i}: reward {out['reward_mean'].item():.3f}  kl_ref {out['kl_ref'].item():.4f}")
