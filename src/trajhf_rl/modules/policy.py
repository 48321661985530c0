"""The planner's reverse step as a TorchRL policy, and the frozen reference every objective shares.

- :class:`TrajectoryNormal`: the diagonal Gaussian over a whole [.., L, 2] action;
- :class:`PlannerStep`: (x_t, t, scene_uid) -> (loc, scale) of one reverse step, conditions read
  from the scene cache once per unique scene;
- :func:`make_policy`: the step as a ``ProbabilisticActor`` writing ``action`` and ``action_log_prob``;
- :func:`planner_step`: the one accessor from such an actor to its :class:`PlannerStep`;
- :func:`frozen_copy`, :func:`reference_mean`, :func:`gaussian_step_kl`: the frozen reference (a
  detached parameter copy swapped in with tensordict's ``to_module``), its step mean, and the
  closed-form KL of two equal-std Gaussian steps, for GRPO, PPO and Diffusion-DPO.

The objectives depend on this module, not on the environment (``trajhf_rl.envs``).

Examples:
    >>> import torch
    >>> loc = torch.zeros(3, 4, 2)
    >>> d = TrajectoryNormal(loc, torch.ones_like(loc))
    >>> tuple(d.sample().shape), round(float(gaussian_step_kl(d, loc + 1.0)[0]), 3)  # 8 entries x 1/2
    ((3, 4, 2), 4.0)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.distributions as D
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams
from torch import nn
from torchrl.modules import ProbabilisticActor

from trajhf_rl.device import autocast, check_amp
from trajhf_rl.keys import ENV
from trajhf_rl.modules.planner import DiffusionPlanner

if TYPE_CHECKING:
    from trajhf_rl.modules.scene_cache import SceneCache


class TrajectoryNormal(D.Independent):
    """Diagonal Gaussian over a whole [.., L, 2] action (both dims are the event).

    ``log_prob`` is the exact density: the sum over the L x 2 action entries.
    """

    num_params: int = 2

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor):
        super().__init__(D.Normal(loc, scale), 2)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.mean


class PlannerStep(nn.Module):
    """The planner's reverse step as a policy head: (x_t, t, scene_uid) -> (loc, scale).

    Rows are grouped by scene: the conditions of each *unique* scene are looked up in the cache
    (no grad) or, when ``train_encoder`` and gradients are on, re-encoded once from the cached
    scenes; the denoiser then runs all rows of a scene against one condition set.
    """

    def __init__(
        self,
        planner: DiffusionPlanner,
        cache: SceneCache,
        *,
        std_floor: float = 0.1,
        train_encoder: bool = False,
        amp: str = "none",
    ):
        super().__init__()
        self.planner, self.cache = planner, cache
        self.std_floor, self.train_encoder = std_floor, train_encoder
        self.amp = check_amp(amp)

    def conditions(self, uids: torch.Tensor) -> TensorDict:
        dev = next(self.planner.parameters()).device
        if self.train_encoder and torch.is_grad_enabled():
            return self.planner.encode(self.cache.scenes(uids).to(dev))
        cond = self.cache.conditions(uids)
        if cond is None:  # e.g. a policy in another process than the env: encode once, then cache
            with torch.no_grad():
                cond = self.planner.encode(self.cache.scenes(uids).to(dev))
            self.cache.put_conditions(uids, cond)
        return cond.to(dev)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, scene_uid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with autocast(x_t.device, self.amp):
            mean, std = self._forward(x_t, t, scene_uid)
        return mean.float(), std.float()  # the distribution and its log-prob stay in float32

    def _forward(
        self, x_t: torch.Tensor, t: torch.Tensor, scene_uid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        lead = x_t.shape[:-2]
        x = x_t.reshape(-1, *x_t.shape[-2:])
        tt = t.reshape(-1)
        uid = scene_uid.reshape(-1)
        uniq, inv, counts = torch.unique(uid, return_inverse=True, return_counts=True)
        order = torch.argsort(inv, stable=True)
        cond = self.conditions(uniq)
        if bool((counts == counts[0]).all()):
            c = int(counts[0])
            xg = x[order].reshape(len(uniq), c, *x.shape[-2:])
            tg = tt[order].reshape(len(uniq), c)
            mean, std = self.planner.step_distribution(xg, tg, cond, self.std_floor)
            mean = mean.reshape(-1, *x.shape[-2:])
            std = std.reshape(-1, *x.shape[-2:])
            out_m, out_s = torch.empty_like(mean), torch.empty_like(std)
            out_m[order], out_s[order] = mean, std
        else:  # uneven groups: one condition row per action row
            rows = cond[inv]
            out_m, out_s = self.planner.step_distribution(x.unsqueeze(1), tt.unsqueeze(1), rows, self.std_floor)
            out_m, out_s = out_m[:, 0], out_s[:, 0]
        return out_m.reshape(*lead, *x.shape[-2:]), out_s.reshape(*lead, *x.shape[-2:])


def make_policy(
    planner: DiffusionPlanner,
    cache: SceneCache,
    *,
    std_floor: float = 0.1,
    train_encoder: bool = False,
    spec=None,
    amp: str = "none",
) -> ProbabilisticActor:
    """The planner step as a ``ProbabilisticActor`` over ``TrajectoryNormal`` (log-prob under ``action_log_prob``).

    ``amp="bf16"`` runs the denoiser under bf16 autocast; loc and scale come back in float32.
    """
    step = PlannerStep(planner, cache, std_floor=std_floor, train_encoder=train_encoder, amp=amp)
    module = TensorDictModule(step, in_keys=[ENV.x_t, ENV.t, ENV.scene_uid], out_keys=[ENV.loc, ENV.scale])
    return ProbabilisticActor(
        module,
        in_keys=[ENV.loc, ENV.scale],
        out_keys=[ENV.action],
        distribution_class=TrajectoryNormal,
        return_log_prob=True,
        spec=spec,
    )


def planner_step(actor) -> PlannerStep:
    """The :class:`PlannerStep` inside an actor made by :func:`make_policy` (or the step itself);
    a ``TypeError`` for anything else."""
    if isinstance(actor, PlannerStep):
        return actor
    try:
        step = actor.module[0].module
    except (AttributeError, IndexError, TypeError):
        step = None
    if not isinstance(step, PlannerStep):
        raise TypeError(f"expected an actor from trajhf_rl.modules.policy.make_policy, got {type(actor).__name__}")
    return step


def frozen_copy(module: nn.Module) -> TensorDictParams:
    """A detached copy of ``module``'s parameters and buffers (the frozen reference): swap it in with
    ``with ref.to_module(module): ...``; it never trains (no_convert keeps it out of the optimiser)."""
    return TensorDictParams(TensorDict.from_module(module).detach().clone(), no_convert=True)


@torch.no_grad()
def reference_mean(actor, ref_params: TensorDictParams, obs: TensorDictBase) -> torch.Tensor:
    """The reference policy's step mean on the states ``obs`` (x_t, t, scene_uid): the actor run with
    the frozen parameters swapped into its planner."""
    with ref_params.to_module(planner_step(actor).planner):
        return actor.get_dist(obs.clone()).mean


def step_kl(mean: torch.Tensor, scale: torch.Tensor, ref_loc: torch.Tensor) -> torch.Tensor:
    """``sum ||mean - ref_loc||^2 / (2 scale^2)`` over the last two (L x 2) dims; ``scale`` is detached."""
    return ((mean - ref_loc) ** 2 / (2 * scale.detach() ** 2)).sum((-1, -2))


def gaussian_step_kl(dist, ref_loc: torch.Tensor) -> torch.Tensor:
    """Per-transition ``KL(pi_theta || pi_ref) = sum ||mu_theta - mu_ref||^2 / (2 s^2)`` over the L x 2
    action entries, for equal-std Gaussian steps (the std is the schedule's, not learned)."""
    return step_kl(dist.mean, dist.base_dist.scale, ref_loc)
