"""EM aggregation of K sampled plans into one (MultiPath++ style), computed in log space.

Each sample i is a Gaussian N(mu_i, Sigma_i) over the flattened (x, y) waypoints with weight
p_i (uniform 1/K by default) and ``Sigma_i = sample_std^2 I``. Steps:

1. Greedy start: repeatedly pick the sample whose ``radius``-neighbourhood (ADE in metres) holds
   the most uncovered probability mass, mark its neighbours covered, until ``clusters``
   centroids are chosen or every sample is covered.
2. EM for ``iterations`` steps, with soft (default) or hard assignments r_im:
   ``log r_im = log pi_m + log N(mu_i; mu_m, Sigma_m + Sigma_i) - logsumexp_m(...)``;
   ``q_m = sum_i p_i r_im``, ``mu_m = sum_i p_i r_im mu_i / q_m``,
   ``Sigma_m = sum_i p_i r_im [Sigma_i + (mu_i - mu_m)^2] / q_m`` (diagonal), floored at
   ``min_std^2``; ``pi_m = q_m``.
3. Return the mean of the heaviest cluster and the cluster weights.

Constants (the paper leaves them open): ``radius`` 2.0 m, ``sample_std`` 1.0 m, ``min_std``
0.1 m, ``clusters`` 3, ``iterations`` 25 (the paper's count). Densities are never multiplied
raw (the numerically unstable choice of the one public re-implementation): every product is a
sum of logs, normalised with logsumexp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class EMConfig:
    clusters: int = 3
    iterations: int = 25
    radius: float = 2.0
    sample_std: float = 1.0
    min_std: float = 0.1
    hard: bool = False


def _log_normal_diag(x: torch.Tensor, mu: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    # x [B, K, 1, D], mu [B, 1, M, D], var [B, K, M, D] -> [B, K, M]
    return -0.5 * (((x - mu) ** 2) / var + torch.log(2 * math.pi * var)).sum(-1)


def em_aggregate(
    samples: torch.Tensor, weights: torch.Tensor | None = None, cfg: EMConfig | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Aggregate samples [B, K, L, >=2] into plans [B, L, 2] and cluster weights [B, M].

    Examples:
        >>> s = torch.zeros(1, 5, 8, 2); s[0, :4, :, 0] = torch.arange(1, 9.0); s[0, 4, :, 1] = 9.0
        >>> plan, w = em_aggregate(s)
        >>> torch.allclose(plan[0, :, 0], torch.arange(1, 9.0), atol=1e-3), round(w.max().item(), 2)
        (True, 0.8)
    """
    cfg = cfg or EMConfig()
    if samples.ndim != 4 or samples.shape[-1] < 2:
        raise ValueError(f"expected samples [B, K, L, D>=2], got {tuple(samples.shape)}")
    xy = samples[..., :2].float()
    b, k, l_, _ = xy.shape
    flat = xy.reshape(b, k, l_ * 2)
    p = torch.full((b, k), 1.0 / k, device=xy.device) if weights is None else weights / weights.sum(-1, keepdim=True)
    m = min(cfg.clusters, k)
    # greedy start
    ade = (xy[:, :, None] - xy[:, None, :]).norm(dim=-1).mean(-1)  # [B, K, K]
    near = ade <= cfg.radius
    covered = torch.zeros(b, k, dtype=torch.bool, device=xy.device)
    centres = torch.zeros(b, m, l_ * 2, device=xy.device)
    active = torch.zeros(b, m, dtype=torch.bool, device=xy.device)
    for j in range(m):
        mass = (near & ~covered[:, None, :]).float() @ p.unsqueeze(-1)  # [B, K, 1]
        mass = mass.squeeze(-1).masked_fill(covered, -1.0)
        best = mass.argmax(-1)  # [B]
        ok = mass.gather(1, best[:, None]).squeeze(1) > 0
        centres[:, j] = flat[torch.arange(b), best]
        active[:, j] = ok
        covered |= near[torch.arange(b), best] & ok[:, None]
    s_var = cfg.sample_std**2
    var = torch.full((b, m, l_ * 2), s_var, device=xy.device)
    log_pi = torch.where(
        active, torch.full((b, m), -math.log(m), device=xy.device), torch.full((b, m), -1e9, device=xy.device)
    )
    x = flat[:, :, None, :]
    for _ in range(cfg.iterations):
        logp = log_pi[:, None, :] + _log_normal_diag(x, centres[:, None], var[:, None] + s_var)  # [B, K, M]
        if cfg.hard:
            r = torch.nn.functional.one_hot(logp.argmax(-1), m).float()
        else:
            r = torch.softmax(logp, dim=-1)
        w = p[..., None] * r  # [B, K, M]
        q = w.sum(1)  # [B, M]
        qs = q.clamp_min(1e-12)
        centres_new = torch.einsum("bkm,bkd->bmd", w, flat) / qs[..., None]
        diff2 = (flat[:, :, None, :] - centres_new[:, None]) ** 2
        var = (torch.einsum("bkm,bkmd->bmd", w, diff2 + s_var) / qs[..., None]).clamp_min(cfg.min_std**2)
        alive = q > 1e-9
        centres = torch.where(alive[..., None], centres_new, centres)
        log_pi = torch.where(alive, torch.log(qs), torch.full_like(q, -1e9))
    weights_out = torch.softmax(log_pi, -1)
    best = weights_out.argmax(-1)
    plan = centres[torch.arange(b), best].reshape(b, l_, 2)
    return plan, weights_out
