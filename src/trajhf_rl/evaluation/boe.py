"""BOE (better-or-equal rate) and automatic judges (docs/method.md section 8).

Each evaluator says, per scene, model 1 better (+1), tie (0) or model 2 better (-1), blind to
which model is which; ``BOE_m1 = |h >= 0| / |D|``, averaged over evaluators. Human judgments
(the labeling tool) and automatic judges go through the same :func:`boe`.

The *style-oracle judge* prefers the plan whose style statistics (mean speed and time headway)
are closer to those of the scene's target-style ground truth:
``d = |speed - speed_gt| / speed_scale + |headway - headway_gt| / headway_scale`` (headway
without a leader counts as ``cap`` seconds); a difference within ``tie`` is a tie. A style file's
``oracle:`` section names other statistics and their scales (a smooth style: jerk, |acceleration|).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from trajhf_rl.data.style_stats import style_statistics


def boe(judgments: torch.Tensor) -> dict:
    """judgments [E, N] in {-1, 0, +1} (E evaluators, N scenes) -> BOE per evaluator and mean, with
    the shares of strict wins, losses and ties beside it (``boe = wins + ties``: a model identical to
    its reference scores BOE 1 with no wins), and the decisive judgment: the win rate among the
    decided scenes ``decisive = wins / (wins + losses)`` and its two-sided sign-test p-value
    (``sign_p``, ties left out; NaN and 1.0 when every scene is a tie).

    Examples:
        >>> r = boe(torch.tensor([[1, 0, -1, 1], [1, 1, 1, -1]]))
        >>> r["boe"], r["wins"], r["ties"], r["losses"], r["decisive"]
        (0.75, 0.625, 0.125, 0.25, 0.7142857142857143)
        >>> round(r["sign_p"], 3)  # 5 wins, 2 losses
        0.453
    """
    if judgments.ndim == 1:
        judgments = judgments.unsqueeze(0)
    if not ((judgments == -1) | (judgments == 0) | (judgments == 1)).all():
        raise ValueError("judgments must be -1, 0 or +1")
    per = (judgments >= 0).float().mean(-1)
    n_win, n_loss = int((judgments > 0).sum()), int((judgments < 0).sum())
    from scipy import stats

    return {
        "boe": float(per.mean()),
        "per_evaluator": per.tolist(),
        "scenes": int(judgments.shape[-1]),
        "ties": float((judgments == 0).float().mean()),
        "wins": float((judgments > 0).float().mean()),
        "losses": float((judgments < 0).float().mean()),
        "decisive": n_win / (n_win + n_loss) if n_win + n_loss else float("nan"),
        "sign_p": float(stats.binomtest(n_win, n_win + n_loss, 0.5).pvalue) if n_win + n_loss else 1.0,
    }


def style_oracle_judge(
    scenes: TensorDict,
    plan_1: torch.Tensor,
    plan_2: torch.Tensor,
    *,
    speed_scale: float = 2.0,
    headway_scale: float = 0.5,
    cap: float = 6.0,
    tie: float = 0.05,
    statistics: dict[str, float] | None = None,
) -> torch.Tensor:
    """+1 where plan_1 [N, L, 3] is closer in style to the ground truth, -1 where plan_2 is, 0 for ties.

    ``statistics``: ``{statistic: scale}`` to compare instead of speed and headway (a style file's
    ``oracle:`` section, :func:`~trajhf_rl.data.profiles.style_rules`), e.g. ``{"jerk": 0.5}``.
    """
    scales = dict(statistics) if statistics else {"speed": speed_scale, "headway": headway_scale}
    gt = style_statistics(scenes)

    def dist(plan):
        st = style_statistics(scenes, plan)
        d = torch.zeros(plan.shape[0])
        for name, scale in scales.items():
            a, b = st[name], gt[name]
            if name == "headway":
                a, b = (torch.nan_to_num(x, nan=cap).clamp(max=cap) for x in (a, b))
            d = d + (a - b).abs() / scale
        return d

    d1, d2 = dist(plan_1), dist(plan_2)
    out = torch.zeros_like(d1, dtype=torch.long)
    out[d1 < d2 - tie] = 1
    out[d2 < d1 - tie] = -1
    return out


@torch.no_grad()
def reward_model_judge(
    model, scenes: TensorDict, plan_1: torch.Tensor, plan_2: torch.Tensor, *, tie: float = 0.0, batch_size: int = 256
) -> torch.Tensor:
    """+1 where a reward model scores plan_1 higher (by more than ``tie``), -1 where plan_2, 0 otherwise.

    Use a model trained on another seed and split than the reward model the policy was optimised
    against, so the judge is not the objective.
    """
    model.eval()
    diffs = []
    for i in range(0, scenes.batch_size[0], batch_size):
        s = scenes[i : i + batch_size]
        cond = model.encoder(s)
        diffs.append(model(s, plan_1[i : i + batch_size], cond) - model(s, plan_2[i : i + batch_size], cond))
    d = torch.cat(diffs)
    out = torch.zeros_like(d, dtype=torch.long)
    out[d > tie] = 1
    out[d < -tie] = -1
    return out
