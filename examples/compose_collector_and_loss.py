"""Compose a TorchRL collector with the DPGRPO loss by hand (the finetune entry point does the same).

python examples/compose_collector_and_loss.py CHECKPOINT DATASET [iterations]
"""

import sys

import torch
from torchrl.collectors import Collector

from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.envs.denoising import DenoisingEnv
from trajhf_rl.envs.rewards import NegativeADEReward
from trajhf_rl.modules.planner import load_planner
from trajhf_rl.modules.policy import make_policy
from trajhf_rl.modules.scene_cache import SceneCache
from trajhf_rl.objectives.grpo import DPGRPOLoss, GroupRelativeAdvantage

checkpoint, data = sys.argv[1], sys.argv[2]
iterations = int(sys.argv[3]) if len(sys.argv) > 3 else 5
torch.set_num_threads(1)

planner = load_planner(checkpoint)  # a pretrained DiffusionPlanner
for p in planner.encoder.parameters():  # finetune the denoiser only
    p.requires_grad_(False)
scenes = SceneDataset(data).split("train")  # memmap: read one batch at a time
cache = SceneCache(store=scenes)  # conditions encoded once per scene
B, K = min(16, scenes.batch_size[0]), 8  # scenes per batch, samples per scene
env = DenoisingEnv(planner, scenes, NegativeADEReward(), num_scenes=B, group_size=K, cache=cache)
policy = make_policy(planner, cache, std_floor=0.1, spec=env.action_spec)  # ProbabilisticActor
collector = Collector(
    env,
    policy,
    frames_per_batch=B * K * env.T,
    total_frames=B * K * env.T * iterations,
    auto_register_policy_transforms=False,
)
advantage = GroupRelativeAdvantage(gamma=0.99)
loss_fn = DPGRPOLoss(policy, alpha=0.1)  # copies the reference parameters now
optim = torch.optim.Adam([p for p in planner.parameters() if p.requires_grad], lr=3e-4)

for i, batch in enumerate(collector):  # batch: [B*K, T] transitions
    advantage(batch)  # writes "advantage" [B*K, T, 1]
    losses = loss_fn(batch)  # loss_objective, loss_bc + detached diagnostics
    optim.zero_grad()
    (losses["loss_objective"] + losses["loss_bc"]).backward()
    optim.step()
    print(f"iter {i}: reward {losses['reward_mean'].item():.3f}  kl_ref {losses['kl_ref'].item():.4f}")
collector.shutdown()
