"""The DDPM schedule (buffers only): betas, posterior coefficients, the reverse-step Gaussian.

Conventions: diffusion steps ``t`` are integers in {1..T}; ``x_0`` is clean, ``x_T`` ~ N(0, I).
Buffers are indexed with ``t`` directly (index 0 holds the t = 0 entries: abar_0 = 1).

- forward: ``x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps``
- x0 from eps: ``x0_hat = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)``
- posterior mean: ``mu = c0_t x0_hat + ct_t x_t`` with
  ``c0_t = beta_t sqrt(abar_{t-1}) / (1 - abar_t)``, ``ct_t = sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t)``
- variance: ``posterior`` (beta_tilde_t = beta_t (1 - abar_{t-1}) / (1 - abar_t), zero at t = 1)
  or ``beta`` (sigma_t^2 = beta_t, as the paper writes it); the std may be floored (RL needs it).
"""

from __future__ import annotations

import math

import torch


def cosine_betas(T: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """Nichol & Dhariwal cosine schedule (as in DPPO), betas clipped at ``max_beta``."""
    steps = torch.arange(T + 1, dtype=torch.float64)
    f = torch.cos(((steps / T) + s) / (1 + s) * math.pi / 2) ** 2
    abar = f / f[0]
    betas = 1 - abar[1:] / abar[:-1]
    return betas.clamp(max=max_beta).float()


def linear_betas(T: int, beta_1: float = 1e-4, beta_T: float = 0.02) -> torch.Tensor:
    """Linear betas, rescaled so that the T-step chain ends as noisy as the 1000-step DDPM one."""
    scale = 1000.0 / T
    return torch.linspace(beta_1 * scale, min(beta_T * scale, 0.999), T)


def gaussian_log_prob(
    x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, reduction: str = "sum", event_dims: int = 2
) -> torch.Tensor:
    """Diagonal Gaussian log-density, reduced over the last ``event_dims`` dims (``sum`` or ``mean``).

    Examples:
        >>> x = torch.zeros(1, 8, 2)
        >>> lp = gaussian_log_prob(x, x, torch.ones(1, 8, 2))
        >>> round(lp.item(), 4) == round(-16 * 0.5 * math.log(2 * math.pi), 4)
        True
    """
    var = std**2
    lp = -((x - mean) ** 2) / (2 * var) - torch.log(std) - 0.5 * math.log(2 * math.pi)
    dims = tuple(range(-event_dims, 0))
    if reduction == "sum":
        return lp.sum(dims)
    if reduction == "mean":
        return lp.mean(dims)
    raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")


class DDPMSchedule(torch.nn.Module):
    """DDPM noise schedule with T steps (default 10, cosine).

    Examples:
        >>> s = DDPMSchedule(T=10)
        >>> x0 = torch.zeros(2, 8, 2); eps = torch.randn(2, 8, 2); t = torch.tensor([1, 10])
        >>> xt = s.q_sample(x0, t, eps)
        >>> torch.allclose(s.predict_x0(xt, t, eps), x0, atol=1e-4)
        True
    """

    def __init__(self, T: int = 10, kind: str = "cosine", variance: str = "posterior"):
        super().__init__()
        if T < 1:
            raise ValueError(f"T must be >= 1, got {T}")
        if kind not in ("cosine", "linear"):
            raise ValueError(f"schedule kind must be 'cosine' or 'linear', got {kind!r}")
        if variance not in ("posterior", "beta"):
            raise ValueError(f"variance must be 'posterior' or 'beta', got {variance!r}")
        self.T, self.kind, self.variance = T, kind, variance
        betas = cosine_betas(T) if kind == "cosine" else linear_betas(T)
        alphas = 1 - betas
        abar = torch.cumprod(alphas.double(), 0).float()
        abar_prev = torch.cat([torch.ones(1), abar[:-1]])
        pad = lambda v, fill: torch.cat([torch.full((1,), fill), v])  # noqa: E731  (index 0 = t = 0)
        self.register_buffer("betas", pad(betas, 0.0))
        self.register_buffer("alphas", pad(alphas, 1.0))
        self.register_buffer("abar", pad(abar, 1.0))
        self.register_buffer("abar_prev", pad(abar_prev, 1.0))
        post_var = betas * (1 - abar_prev) / (1 - abar)
        self.register_buffer("posterior_var", pad(post_var, 0.0))
        self.register_buffer("coef_x0", pad(betas * abar_prev.sqrt() / (1 - abar), 1.0))
        self.register_buffer("coef_xt", pad(alphas.sqrt() * (1 - abar_prev) / (1 - abar), 0.0))

    @staticmethod
    def _b(v: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        out = v[t]
        while out.ndim < like.ndim:
            out = out.unsqueeze(-1)
        return out

    def _check_t(self, t: torch.Tensor, allow_zero: bool = False) -> None:
        lo = 0 if allow_zero else 1
        if t.dtype not in (torch.int64, torch.int32) or (t < lo).any() or (t > self.T).any():
            raise ValueError(f"diffusion steps must be integers in [{lo}, {self.T}], got {t.tolist()}")

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Forward process sample x_t."""
        self._check_t(t)
        ab = self._b(self.abar, t, x0)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * eps

    def predict_x0(self, xt: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        ab = self._b(self.abar, t, xt)
        return (xt - (1 - ab).sqrt() * eps) / ab.sqrt()

    def posterior_mean(self, x0: torch.Tensor, xt: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self._b(self.coef_x0, t, xt) * x0 + self._b(self.coef_xt, t, xt) * xt

    def step_std(self, t: torch.Tensor, floor: float | None = None, like: torch.Tensor | None = None) -> torch.Tensor:
        """Std of the reverse step at t (posterior or beta variance), floored at ``floor``."""
        var = self.posterior_var if self.variance == "posterior" else self.betas
        std = var[t].sqrt()
        if floor is not None:
            std = std.clamp_min(floor)
        if like is not None:
            while std.ndim < like.ndim:
                std = std.unsqueeze(-1)
            std = std.expand_as(like)
        return std

    def reverse_mean(
        self, xt: torch.Tensor, t: torch.Tensor, eps: torch.Tensor, clip_x0: float | None = None
    ) -> torch.Tensor:
        """Mean of p(x_{t-1} | x_t) from the predicted noise (x0_hat optionally clipped)."""
        x0 = self.predict_x0(xt, t, eps)
        if clip_x0 is not None:
            x0 = x0.clamp(-clip_x0, clip_x0)
        return self.posterior_mean(x0, xt, t)

    def to_dict(self) -> dict:
        return {"T": self.T, "kind": self.kind, "variance": self.variance}
