"""Safety selection at inference: the K samples are checked before the EM aggregation.

:class:`SafetySelectedPlanner` wraps any planner with a ``sample`` method. It draws the K samples,
checks each against the plan-level safety terms of :mod:`trajhf_rl.safety` (the same checks
the reward's safety terms and the closed-loop score use: no at-fault overlap with constant-velocity
agents, every corner on a lane, no TTC violation), and EM-aggregates only the samples with the best
pass pattern: every sample that passes every check when there is one; otherwise the ones that pass
the most important checks, in the order given (by default collision, then drivable area, then TTC).
The plan is thus always one of the planner's own modes, never a hand-written manoeuvre; when every
sample passes (most scenes), the plan is the wrapped planner's plan exactly. With ``fallback="brake"``,
where no sample passes every check, the samples' own paths retimed with braking
(:func:`braked_paths`) compete too: the planner's path, driven slower.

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
from trajhf_rl.keys import SCENE
from trajhf_rl.modules.em import EMConfig, em_aggregate
from trajhf_rl.safety import SAFETY_TERMS, samples_passed

SELECT_TERMS = ("collision", "drivable_area", "safe_distance", "ttc")
FALLBACKS = ("brake",)  # what the selection adds when no sample passes every check
BRAKE_DECELS = (2.0, 4.0, 6.0)  # m/s^2: the braked retimings of every sample (6: the closed-loop tracker's limit)


def braked_paths(samples: torch.Tensor, speed: torch.Tensor, decels=BRAKE_DECELS, dt: float = 0.5) -> torch.Tensor:
    """Each sample's path retimed with braking: [B, K, L, >=2] (ego frame, waypoints every ``dt`` s) ->
    [B, K * len(decels), L, 2].

    Along the sample's own path (the polyline from the ego's origin through its waypoints), the braked
    plan covers ``speed * t - a t^2 / 2`` metres by time t (``speed``: the
    ego's speed now, [B]; held once stopped), never more than the sample itself: the same path,
    slower. The k-th sample's retimings are ``k * len(decels) ..``.

    Examples:
        >>> t = torch.arange(1, 9.0) * 0.5
        >>> straight = torch.stack([20.0 * t, 0 * t], -1)[None, None]   # 20 m/s straight on
        >>> b = braked_paths(straight, torch.tensor([20.0]), decels=(4.0,))
        >>> [round(v, 1) for v in b[0, 0, [0, 3, 7], 0].tolist()]       # 20 t - 2 t^2: stopped at 5 s
        [9.5, 32.0, 48.0]
        >>> bool((b[..., 1] == 0).all())                                # on the sample's path
        True
    """
    b, k, n = samples.shape[:3]
    xy = samples[..., :2].float()
    poly = torch.cat([torch.zeros(b, k, 1, 2, dtype=xy.dtype), xy], 2)  # [B, K, L+1, 2] from the origin
    seg = poly[:, :, 1:] - poly[:, :, :-1]
    seg_len = seg.norm(dim=-1)  # [B, K, L]
    cum = torch.cat([torch.zeros(b, k, 1, dtype=xy.dtype), seg_len.cumsum(-1)], -1)  # [B, K, L+1]
    t = torch.arange(1, n + 1, dtype=xy.dtype) * dt
    out = []
    for a in decels:
        stop = (speed.float() / a).clamp(min=0)[:, None]  # [B, 1]
        tt = torch.minimum(t[None], stop)
        s_b = speed.float()[:, None].clamp(min=0) * tt - 0.5 * a * tt**2  # [B, L]
        s_b = torch.minimum(s_b[:, None].expand(b, k, n), cum[..., 1:])  # never ahead of the sample
        idx = torch.searchsorted(cum[..., 1:].contiguous(), s_b.contiguous()).clamp(max=n - 1)  # segment of s_b
        start = cum.gather(-1, idx)
        length = seg_len.gather(-1, idx).clamp(min=1e-6)
        frac = ((s_b - start) / length).clamp(0, 1)[..., None]
        p0 = poly.gather(2, idx[..., None].expand(b, k, n, 2))
        d = seg.gather(2, idx[..., None].expand(b, k, n, 2))
        out.append(p0 + frac * d)
    return torch.stack(out, 2).reshape(b, k * len(decels), n, 2)


class SafetySelectedPlanner(nn.Module):
    """A planner whose K samples pass the safety checks before they are EM-aggregated.

    Args:
        planner: the planner (anything with ``sample(scenes, k, **kw)`` -> ``samples`` [B, K, L, 3]).
        terms: the checks, most important first (names of :data:`trajhf_rl.safety.SAFETY_TERMS`).
        fallback: None, or ``"brake"``: where no sample passes every check, each sample's path retimed
            with braking at :data:`BRAKE_DECELS` competes in the selection (``fallback_used`` [B]: the
            scenes whose plan came from them).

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

    def __init__(self, planner: nn.Module, terms: tuple[str, ...] = SELECT_TERMS, fallback: str | None = None) -> None:
        super().__init__()
        unknown = sorted(set(terms) - set(SAFETY_TERMS))
        if unknown or not terms:
            raise ValueError(f"safety selection terms {list(terms)}: expected names from {sorted(SAFETY_TERMS)}")
        if fallback is not None and fallback not in FALLBACKS:
            raise ValueError(f"safety selection fallback {fallback!r}: expected one of {list(FALLBACKS)} or None")
        self.planner = planner
        self.term_names = tuple(terms)
        self.fallback = fallback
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
        worth = 2.0 ** torch.arange(n - 1, -1, -1, dtype=torch.float32)
        # lexicographic pass pattern: check j is worth more than every later check together
        rank = (passed.float() * worth).sum(-1)  # [B, K]
        candidates = samples[..., :2]
        used = torch.zeros(samples.shape[0], dtype=torch.bool, device=samples.device)
        if self.fallback == "brake":
            used = ~passed.all(-1).any(-1)  # [B]: no sample passes every check
            if used.any():
                speed = scenes.get(SCENE.ego_state)[..., 0].to(samples.device)
                braked = braked_paths(samples, speed)  # [B, K * len(BRAKE_DECELS), L, 2]
                b_rank = (self.passed(scenes, with_heading(braked)).float() * worth).sum(-1)
                b_rank = torch.where(used[:, None], b_rank, torch.full_like(b_rank, -1.0))  # only where needed
                candidates = torch.cat([candidates, braked.to(candidates.dtype)], 1)
                rank = torch.cat([rank, b_rank], 1)
        chosen = rank == rank.max(-1, keepdim=True).values
        plan_xy, weights = em_aggregate(candidates, chosen.float(), cfg=em)
        out.set("plan", with_heading(plan_xy))
        out.set("cluster_weights", weights)
        out.set("safety_passed", passed)
        out.set("selected", chosen[:, : samples.shape[1]])
        out.set("fallback_used", used & ~chosen[:, : samples.shape[1]].any(-1))
        return out

    def forward(self, scenes: TensorDict, k: int = 8, generator: torch.Generator | None = None) -> TensorDict:
        """TensorDict in, TensorDict out, as the wrapped planner's ``forward``: writes ``planner.*``."""
        out = self.plan(scenes, k, generator=generator)
        for key in ("samples", "plan", "cluster_weights", "selected"):
            scenes.set(("planner", key), out.get(key))
        return scenes
