"""Displacement metrics over K samples and DiffusionDrive-style diversity.

Shapes: predictions ``[B, K, L, D]`` (D >= 2: x, y[, heading]), ground truth ``[B, L, D]``.
Distances are L2 in metres on (x, y).

Diversity (DiffusionDrive): ``1 - mean_i Area(tau_i) / Area(union_j tau_j)``. Footprint
convention: the area a trajectory sweeps is the union of the ego's rectangle (``length`` x
``width``, default 4.8 m x 2.0 m) placed at poses interpolated along the path from the current
pose (origin, heading 0; so every plan shares the ego's own box) through the L waypoints
every ``step`` metres (default 0.25 m), with the heading of the path segment (or the
waypoints' heading column when ``use_heading``). Areas are counted on a ``grid`` metre raster
(default 0.25 m) by sampling each rectangle at half-cell spacing. K identical plans give 0;
two straight plans of length D, one forward and one backward, give
``1 - A / (2A - A_ego)`` with ``A = (D + length) * width``.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict


def _check(pred: torch.Tensor, gt: torch.Tensor) -> None:
    if pred.ndim != 4 or gt.ndim != 3:
        raise ValueError(
            "expected predictions [B, K, L, D] and ground truth [B, L, D], "
            f"got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    if pred.shape[0] != gt.shape[0] or pred.shape[2] != gt.shape[1] or pred.shape[-1] < 2 or gt.shape[-1] < 2:
        raise ValueError(
            f"predictions {tuple(pred.shape)} and ground truth {tuple(gt.shape)} disagree on B or L (or D < 2)"
        )


def displacement_metrics(pred: torch.Tensor, gt: torch.Tensor) -> TensorDict:
    """minADE, meanADE, minFDE, meanFDE per scene ([B] each).

    Examples:
        >>> gt = torch.zeros(1, 8, 2)
        >>> pred = torch.zeros(1, 2, 8, 2); pred[0, 1, :, 1] = 2.0
        >>> m = displacement_metrics(pred, gt)
        >>> m["min_ade"].item(), m["mean_ade"].item(), m["mean_fde"].item()
        (0.0, 1.0, 1.0)
    """
    _check(pred, gt)
    d = (pred[..., :2] - gt[:, None, :, :2]).norm(dim=-1)  # [B, K, L]
    ade = d.mean(-1)
    fde = d[..., -1]
    return TensorDict(
        {
            "min_ade": ade.min(-1).values,
            "mean_ade": ade.mean(-1),
            "min_fde": fde.min(-1).values,
            "mean_fde": fde.mean(-1),
        },
        batch_size=[pred.shape[0]],
    )


def _footprint_cells(
    traj: np.ndarray, length: float, width: float, grid: float, step: float, use_heading: bool
) -> np.ndarray:
    pts = np.concatenate([np.zeros((1, 2)), traj[:, :2]], axis=0)
    hd = np.concatenate([[0.0], traj[:, 2]]) if (use_heading and traj.shape[1] >= 3) else None
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    poses = []
    for i in range(len(seg)):
        n = max(1, int(np.ceil(seg_len[i] / step)))
        t = np.arange(n) / n
        p = pts[i] + t[:, None] * seg[i]
        if hd is not None:
            h = hd[i] + t * (hd[i + 1] - hd[i])
        else:
            h = np.full(n, np.arctan2(seg[i, 1], seg[i, 0]) if seg_len[i] > 1e-6 else 0.0)
        poses.append(np.concatenate([p, h[:, None]], axis=1))
    last_h = hd[-1] if hd is not None else (poses[-1][-1, 2] if poses else 0.0)
    poses.append(np.array([[pts[-1, 0], pts[-1, 1], last_h]]))
    poses = np.concatenate(poses, axis=0)
    half = grid / 2
    u = np.arange(-length / 2 + half / 2, length / 2, half)
    v = np.arange(-width / 2 + half / 2, width / 2, half)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    body = np.stack([uu.ravel(), vv.ravel()], axis=1)  # [M, 2]
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    wx = poses[:, :1] + body[None, :, 0] * c - body[None, :, 1] * s
    wy = poses[:, 1:2] + body[None, :, 0] * s + body[None, :, 1] * c
    ix = np.floor(wx / grid).astype(np.int64).ravel()
    iy = np.floor(wy / grid).astype(np.int64).ravel()
    return np.unique(ix * 10_000_019 + iy)


def diversity(
    pred: torch.Tensor,
    *,
    length: float = 4.8,
    width: float = 2.0,
    grid: float = 0.25,
    step: float = 0.25,
    use_heading: bool = False,
) -> torch.Tensor:
    """DiffusionDrive diversity per scene ([B]) of predictions [B, K, L, D] (see module doc).

    Examples:
        >>> a = torch.zeros(1, 2, 8, 2); a[..., 0] = torch.arange(1, 9.0)
        >>> diversity(a).item()
        0.0
        >>> a[0, 1, :, 0] *= -1  # one plan forward, one backward: they share only the ego box
        >>> round(diversity(a).item(), 2)
        0.38
    """
    if pred.ndim != 4:
        raise ValueError(f"expected predictions [B, K, L, D], got {tuple(pred.shape)}")
    arr = pred.detach().cpu().double().numpy()
    out = []
    for b in range(arr.shape[0]):
        cells = [_footprint_cells(arr[b, k], length, width, grid, step, use_heading) for k in range(arr.shape[1])]
        union = np.unique(np.concatenate(cells)).size
        out.append(1.0 - np.mean([c.size for c in cells]) / union)
    return torch.tensor(out, dtype=torch.float32)


def pairwise_diversity(pred: torch.Tensor) -> torch.Tensor:
    """Mean pairwise L2 distance between the K samples, averaged over waypoints ([B], metres)."""
    xy = pred[..., :2]
    k = xy.shape[1]
    d = (xy[:, :, None] - xy[:, None, :]).norm(dim=-1).mean(-1)  # [B, K, K]
    return d.sum((-1, -2)) / max(k * (k - 1), 1)
