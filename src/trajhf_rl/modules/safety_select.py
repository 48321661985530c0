"""Safety selection at inference: the K samples are checked before the EM aggregation.

:class:`SafetySelectedPlanner` wraps any planner with a ``sample`` method. It draws the K samples,
checks each against the plan-level safety terms of :mod:`trajhf_rl.safety` (the same checks
the reward's safety terms and the closed-loop score use: no at-fault overlap with constant-velocity
agents, every corner on a lane, no TTC violation), and EM-aggregates only the samples with the best
pass pattern: every sample that passes every check when there is one; otherwise the ones that pass
the most important checks, in the order given (by default collision, then drivable area, then TTC).
The plan is thus always one of the planner's own modes, never a hand-written manoeuvre; when every
sample passes (most scenes), the plan is the wrapped planner's plan exactly.

This is the selection a scorer-based planner does at inference (a learned or rule-based scorer
ranking the generated proposals); here the scorer is the rule-based safety checks. It is an
inference-time option, reported as its own row ("+ safety selection"): what it adds on top of a
planner is measured, never folded into the planner's own figures (docs/safety.md).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from trajhf_rl.diffusion.actions import with_heading
from trajhf_rl.modules.em import EMConfig, em_aggregate
from trajhf_rl.safety import SAFETY_TERMS, samples_passed

SELECT_TERMS = ("collision", "drivable_area", "safe_distance", "ttc")


class SafetySelectedPlanner(nn.Module):
    """A planner whose K samples pass the safety checks before they are EM-aggregated.

    Args:
        planner: the planner (anything with ``sample(scenes, k, **kw)`` -> ``samples`` [B, K, L, 3]).
        terms: the checks, most important first (names of :data:`trajhf_rl.safety.SAFETY_TERMS`).

    ``plan`` returns what the planner's ``plan`` returns (``samples``, ``plan``, ``cluster_weights``),
    plus ``safety_passed`` [B, K, len(terms)] (bool) and ``selected`` [B, K] (the samples aggregated).

    Examples:
        >>> import torch
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> class TwoSpeeds(torch.nn.Module):  # a stand-in planner: 3 samples at 20 m/s, 1 at 8 m/s
        ...     def sample(self, scenes, k, **kw):
        ...         t = torch.arange(1, 9.0) * 0.5
        ...         plans = [torch.stack([v * t, 0 * t, 0 * t], -1) for v in (20.0, 20.0, 20.0, 8.0)]
        ...         return TensorDict({"samples": torch.stack(plans)[None]}, batch_size=[1])
        >>> td = empty_scenes(1)
        >>> td["ego", "size"][:] = torch.tensor([5.0, 2.0])
        >>> td["agents", "mask"][0, 0] = True               # a stopped car 40 m ahead
        >>> td["agents", "pose"][0, 0] = torch.tensor([40.0, 0.0, 0.0])
        >>> td["agents", "size"][0, 0] = torch.tensor([5.0, 2.0])
        >>> out = SafetySelectedPlanner(TwoSpeeds(), terms=("collision",)).plan(td, 4)
        >>> out["selected"].tolist(), round(float(out["plan"][0, -1, 0]), 1)  # the one that stops short
        ([[False, False, False, True]], 32.0)
    """

    def __init__(self, planner: nn.Module, terms: tuple[str, ...] = SELECT_TERMS) -> None:
        super().__init__()
        unknown = sorted(set(terms) - set(SAFETY_TERMS))
        if unknown or not terms:
            raise ValueError(f"safety selection terms {list(terms)}: expected names from {sorted(SAFETY_TERMS)}")
        self.planner = planner
        self.term_names = tuple(terms)
        self.checks = nn.ModuleList(SAFETY_TERMS[name]() for name in terms)

    @property
    def schema(self):
        return self.planner.schema

    def sample(self, scenes: TensorDict, k: int = 8, **kw) -> TensorDict:
        """The wrapped planner's samples (unchanged)."""
        return self.planner.sample(scenes, k, **kw)

    @torch.no_grad()
    def passed(self, scenes: TensorDict, samples: torch.Tensor) -> torch.Tensor:
        """[B, K, len(terms)] bool: which samples [B, K, L, 3] pass which check on their scene."""
        return samples_passed(scenes, samples, self.checks)

    @torch.no_grad()
    def plan(self, scenes: TensorDict, k: int = 8, *, em: EMConfig | None = None, **kw) -> TensorDict:
        """K samples, the checks, and the EM-aggregated plan [B, L, 3] of the best-passing samples."""
        out = self.planner.sample(scenes, k, **kw)
        samples = out.get("samples")
        passed = self.passed(scenes, samples)
        n = passed.shape[-1]
        # lexicographic pass pattern: check j is worth more than every later check together
        rank = (passed.float() * (2.0 ** torch.arange(n - 1, -1, -1, dtype=torch.float32))).sum(-1)  # [B, K]
        selected = rank == rank.max(-1, keepdim=True).values
        plan_xy, weights = em_aggregate(samples, selected.float(), cfg=em)
        out.set("plan", with_heading(plan_xy))
        out.set("cluster_weights", weights)
        out.set("safety_passed", passed)
        out.set("selected", selected)
        return out

    def forward(self, scenes: TensorDict, k: int = 8, generator: torch.Generator | None = None) -> TensorDict:
        """TensorDict in, TensorDict out, as the wrapped planner's ``forward``: writes ``planner.*``."""
        out = self.plan(scenes, k, generator=generator)
        for key in ("samples", "plan", "cluster_weights", "selected"):
            scenes.set(("planner", key), out.get(key))
        return scenes
