"""Driving geometry shared by the closed-loop score and the plan-level safety rewards (torch, batched).

One implementation of each check, used in two places: :mod:`trajhf_rl.evaluation.pdms` and
:mod:`trajhf_rl.envs.closed_loop` score an executed episode with them (numpy in, numpy out through
thin wrappers), and :mod:`trajhf_rl.safety` scores a planned trajectory against a scene's
agents and lanes with them (tensors, batched over plans). The definitions follow NAVSIM's PDMS
(docs/method.md section 8, docs/closed_loop.md):

- oriented boxes and their overlap by the separating-axis test (:func:`box_corners`,
  :func:`boxes_intersect`);
- a point is on a lane when its projection onto the lane's centreline polyline lies within half
  the lane width (:func:`on_any_lane`), the polyline's ends extended by ``end_margin`` metres, as
  highway-env's ``on_lane`` does with one vehicle length;
- kinematic signals from finite differences of speed and heading, filtered as NAVSIM's comfort metrics
  filter them (Savitzky-Golay fits, :func:`savgol`), and NAVSIM's comfort bounds
  (:func:`motion_signals`, :func:`comfortable`).

Examples:
    >>> import torch
    >>> a = box_corners(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0), 4.0, 2.0)
    >>> b = box_corners(torch.tensor([3.0, 5.0]), torch.zeros(2), torch.zeros(2), 4.0, 2.0)
    >>> boxes_intersect(a, b).tolist()
    [True, False]
"""

from __future__ import annotations

import functools
import math

import torch

# NAVSIM v1.1 comfort bounds (docs/method.md section 8)
COMFORT_BOUNDS = {
    "lon_acc": (-4.05, 2.40),
    "lat_acc": 4.89,
    "jerk": 8.37,
    "lon_jerk": 4.13,
    "yaw_acc": 1.93,
    "yaw_rate": 0.95,
}
TTC_HORIZONS = (0.3, 0.6, 0.9)  # s, constant-velocity projections (NAVSIM)


def box_corners(x, y, heading, length, width) -> torch.Tensor:
    """Corners [..., 4, 2] of oriented boxes centred at (x, y) (all arguments broadcast).

    The corner order is front-left, front-right, rear-right, rear-left.
    """
    x, y, h = torch.as_tensor(x), torch.as_tensor(y), torch.as_tensor(heading)
    dtype = torch.promote_types(torch.promote_types(x.dtype, y.dtype), h.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    x, y, h = x.to(dtype), y.to(dtype), h.to(dtype)
    length = torch.as_tensor(length, dtype=dtype, device=x.device)
    width = torch.as_tensor(width, dtype=dtype, device=x.device)
    x, y, h, length, width = torch.broadcast_tensors(x, y, h, length, width)
    c, s = torch.cos(h)[..., None], torch.sin(h)[..., None]
    sign_x = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=dtype, device=x.device)
    sign_y = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=dtype, device=x.device)
    dx, dy = sign_x * length[..., None] / 2, sign_y * width[..., None] / 2
    return torch.stack([x[..., None] + dx * c - dy * s, y[..., None] + dx * s + dy * c], -1)


def boxes_intersect(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis overlap test of oriented rectangles a [..., 4, 2] and b [..., 4, 2] -> [...] bool.

    Touching boxes count as overlapping. ``a`` and ``b`` broadcast against each other.
    """
    a, b = torch.broadcast_tensors(torch.as_tensor(a), torch.as_tensor(b))
    hit = torch.ones(a.shape[:-2], dtype=torch.bool, device=a.device)
    for poly in (a, b):
        for i in range(2):  # two edge normals per rectangle
            edge = poly[..., i + 1, :] - poly[..., i, :]
            axis = torch.stack([-edge[..., 1], edge[..., 0]], -1)
            pa = (a * axis[..., None, :]).sum(-1)
            pb = (b * axis[..., None, :]).sum(-1)
            hit &= (pa.amax(-1) >= pb.amin(-1)) & (pb.amax(-1) >= pa.amin(-1))
    return hit


def ttc_violation(
    ego_xy: torch.Tensor,
    ego_heading: torch.Tensor,
    ego_velocity: torch.Tensor,
    ego_size: torch.Tensor,
    other_xy: torch.Tensor,
    other_heading: torch.Tensor,
    other_velocity: torch.Tensor,
    other_size: torch.Tensor,
    other_mask: torch.Tensor,
    horizons: tuple[float, ...] = TTC_HORIZONS,
    max_distance: float = 60.0,
) -> torch.Tensor:
    """NAVSIM's time-to-collision test: does the ego, projected ``horizons`` seconds ahead at constant
    velocity, overlap an agent ahead of it (within ``max_distance``) projected the same way?

    Shapes: the ego's ``xy`` / ``velocity`` / ``size`` [..., 2] and ``heading`` [...]; the agents' the same
    with an agent dim before them ([..., A, 2], [..., A]; any of them broadcast). Returns [...] bool.

    Examples:
        >>> import torch
        >>> z, one = torch.zeros(2), torch.ones(1, dtype=torch.bool)
        >>> size = torch.tensor([5.0, 2.0])
        >>> v = torch.tensor([20.0, 0.0])
        >>> ttc = lambda gap: ttc_violation(z, torch.tensor(0.0), v, size, torch.tensor([[gap, 0.0]]),
        ...                                 torch.zeros(1), torch.zeros(1, 2), size[None], one)
        >>> ttc(20.0).item(), ttc(30.0).item()    # a stopped car 20 m / 30 m ahead, the ego at 20 m/s
        (True, False)
    """
    c, s = torch.cos(ego_heading)[..., None], torch.sin(ego_heading)[..., None]
    rel = other_xy - ego_xy[..., None, :]
    ahead = rel[..., 0] * c + rel[..., 1] * s > 0
    sel = ahead & (rel.norm(dim=-1) < max_distance) & other_mask
    hit = torch.zeros_like(sel)
    for tau in horizons:
        e = ego_xy + ego_velocity * tau
        ego = box_corners(e[..., 0], e[..., 1], ego_heading, ego_size[..., 0], ego_size[..., 1])
        o = other_xy + other_velocity * tau
        other = box_corners(o[..., 0], o[..., 1], other_heading, other_size[..., 0], other_size[..., 1])
        hit |= boxes_intersect(ego[..., None, :, :], other) & sel
    return hit.any(-1)


def on_any_lane(
    points: torch.Tensor,
    lanes: torch.Tensor,
    lanes_mask: torch.Tensor,
    lane_width: torch.Tensor,
    *,
    end_margin: float = 5.0,
    open_x: tuple[float, float] | None = None,
) -> torch.Tensor:
    """Whether each point lies on at least one lane.

    Args:
        points: [B, M, 2] points (any M per batch row, e.g. all plan corners).
        lanes: [B, P, S, 2] lane centreline polylines; ``lanes_mask`` [B, P, S] marks the valid points
            (a lane's valid points are a prefix or any subset in order).
        lane_width: [B, P] lane widths in metres.
        end_margin: metres the first and last segment of every lane are extended by.
        open_x: (x_lo, x_hi): a lane whose first valid point lies at x <= x_lo (last at x >= x_hi) is
            extended without limit backward (forward): its polyline was cut at the scene's crop box, the
            road goes on. A lane that ends inside the box ends there (a merge lane's end).

    Returns:
        [B, M] bool: on a lane when, for some valid segment of some lane, the point's projection falls
        on the segment (the end segments extended by ``end_margin``) and lies within half the width.

    Examples:
        >>> import torch
        >>> lane = torch.stack([torch.linspace(0, 100, 11), torch.zeros(11)], -1)[None, None]   # y = 0
        >>> pts = torch.tensor([[[50.0, 1.9], [50.0, 2.1], [103.0, 0.0], [106.0, 0.0]]])
        >>> on_any_lane(pts, lane, torch.ones(1, 1, 11, dtype=torch.bool), torch.tensor([[4.0]])).tolist()
        [[True, False, True, False]]
    """
    if points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(f"points must be [B, M, 2], got {tuple(points.shape)}")
    if lanes.dim() != 4 or lanes.shape[-1] != 2:
        raise ValueError(f"lanes must be [B, P, S, 2], got {tuple(lanes.shape)}")
    dtype = torch.promote_types(points.dtype, lanes.dtype)
    points, lanes = points.to(dtype), lanes.to(dtype)
    p0, p1 = lanes[:, :, :-1], lanes[:, :, 1:]  # [B, P, S-1, 2]
    valid = lanes_mask[:, :, :-1] & lanes_mask[:, :, 1:]
    seg = p1 - p0
    length = seg.norm(dim=-1).clamp_min(1e-9)  # [B, P, S-1]
    u = seg / length[..., None]
    # which valid segment is a lane's first / last: extend those by end_margin
    idx = torch.arange(valid.shape[-1], device=valid.device).expand_as(valid)
    big = valid.shape[-1] + 1
    first = torch.where(valid, idx, big).amin(-1, keepdim=True)
    last = torch.where(valid, idx, -1).amax(-1, keepdim=True)
    start_margin = torch.full_like(length, end_margin)
    stop_margin = torch.full_like(length, end_margin)
    if open_x is not None:
        first_x = torch.where(idx == first, p0[..., 0], math.inf).amin(-1, keepdim=True)
        last_x = torch.where(idx == last, p1[..., 0], -math.inf).amax(-1, keepdim=True)
        start_margin = torch.where(first_x <= open_x[0], 1e9, start_margin)
        stop_margin = torch.where(last_x >= open_x[1], 1e9, stop_margin)
    lo = torch.where(idx == first, -start_margin, 0.0)
    hi = length + torch.where(idx == last, stop_margin, 0.0)
    rel = points[:, None, None, :, :] - p0[..., None, :]  # [B, P, S-1, M, 2]
    along = (rel * u[..., None, :]).sum(-1)
    across = (rel[..., 0] * u[..., None, 1] - rel[..., 1] * u[..., None, 0]).abs()
    half = (lane_width.to(dtype) / 2)[:, :, None, None]
    on = valid[..., None] & (along >= lo[..., None]) & (along <= hi[..., None]) & (across <= half)
    return on.flatten(1, 2).any(1)


def unwrap(angle: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Angles with the 2 pi jumps along ``dim`` removed (``np.unwrap`` with its default discontinuity pi).

    Examples:
        >>> import math, torch
        >>> unwrap(torch.tensor([3.0, -3.0, 3.1])).sub(torch.tensor([3.0, 2 * math.pi - 3.0, 3.1])).abs().max() < 1e-6
        tensor(True)
    """
    d = torch.diff(angle, dim=dim)
    dd = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
    dd = torch.where((dd == -math.pi) & (d > 0), torch.full_like(dd, math.pi), dd)
    corr = torch.where(d.abs() < math.pi, torch.zeros_like(dd), dd - d)
    zero = torch.zeros_like(angle.narrow(dim, 0, 1))
    return angle + torch.cat([zero, corr.cumsum(dim)], dim)


def _grad(v: torch.Tensor, dt: float) -> torch.Tensor:
    """d v / dt along the last dim: central differences inside, second-order one-sided at the ends
    (exact for quadratics everywhere); zeros for a single frame."""
    if v.shape[-1] < 2:
        return torch.zeros_like(v)
    return torch.gradient(v, spacing=dt, dim=-1, edge_order=2 if v.shape[-1] >= 3 else 1)[0]


@functools.lru_cache(maxsize=128)
def _savgol_matrix(n: int, window: int, poly: int, deriv: int, dt: float) -> torch.Tensor:
    w = min(window, n)
    poly = min(poly, w - 1)
    m = torch.zeros(n, n, dtype=torch.float64)
    if deriv > poly:
        return m  # the fitted polynomial has no such derivative
    half = (w - 1) // 2
    powers = torch.arange(poly + 1, dtype=torch.float64)
    for i in range(n):
        a = min(max(i - half, 0), n - w)  # the window, shifted inside at the ends
        x = (torch.arange(a, a + w, dtype=torch.float64) - i) * dt
        pinv = torch.linalg.pinv(x[:, None] ** powers)  # [poly + 1, w]: least-squares polynomial coefficients
        m[i, a : a + w] = pinv[deriv] * math.factorial(deriv)
    return m


def savgol(values: torch.Tensor, window: int, poly: int, deriv: int = 0, dt: float = 1.0) -> torch.Tensor:
    """Savitzky-Golay filter along the last dim: at every frame, the ``deriv``-th derivative at that frame of
    the least-squares polynomial of degree ``poly`` through the ``window`` frames around it (``window`` capped
    at the length; at the ends the window is shifted inside, scipy's ``mode="interp"``; a window as long as
    the signal is one global fit). Odd windows match ``scipy.signal.savgol_filter``; an even window is
    centred one half-frame later (frames ``i - (w-1)//2 .. i + w//2``) and evaluated at the frame itself.

    Examples:
        >>> import torch
        >>> t = torch.arange(10, dtype=torch.float64) * 0.1
        >>> torch.allclose(savgol(3 * t**2, 5, 2, deriv=1, dt=0.1), 6 * t)   # quadratics are kept exactly
        True
        >>> (savgol(torch.tensor([0.0, 0, 1, 0, 0]), 5, 2)[2] * 35).round().item()   # the classic 17/35 centre tap
        17.0
    """
    v = torch.as_tensor(values)
    n = v.shape[-1]
    if n < 2:
        return torch.zeros_like(v) if deriv else v.clone()
    m = _savgol_matrix(n, int(window), int(poly), int(deriv), float(dt)).to(dtype=v.dtype, device=v.device)
    return v @ m.T


ACC_WINDOW = 8  # frames: NAVSIM's smoothing of the acceleration before its jerk
YAW_WINDOW = 5  # frames: NAVSIM's Savitzky-Golay window of the yaw rate and yaw acceleration


def motion_signals(heading: torch.Tensor, speed: torch.Tensor, dt: float) -> dict[str, torch.Tensor]:
    """Kinematic signals [..., F] of a track from its speed and heading [..., F], filtered as NAVSIM's
    comfort metrics filter them (Savitzky-Golay, :func:`savgol`; F is the scored horizon, 4 s):

    - the raw accelerations: longitudinal ``a_x = dv/dt``, lateral ``a_y = v dh/dt`` (finite differences,
      heading unwrapped);
    - ``lon_acc``, ``lat_acc``: ``a_x``, ``a_y`` smoothed by one quadratic fit over the whole horizon;
    - ``lon_jerk``: the derivative of a quadratic fit over the horizon of ``a_x`` smoothed over
      :data:`ACC_WINDOW` frames; ``jerk``: the same of the acceleration magnitude ``|(a_x, a_y)|``;
    - ``yaw_rate``, ``yaw_acc``: the first derivative (quadratic) and second derivative (cubic) of the
      heading over :data:`YAW_WINDOW` frames.

    Examples:
        >>> import torch
        >>> f = torch.arange(20) * 0.1
        >>> round(float(motion_signals(0 * f, 10 + 1.0 * f, 0.1)["lon_acc"][5]), 3)   # 1 m/s^2, straight
        1.0
    """
    h = unwrap(torch.as_tensor(heading))
    v = torch.as_tensor(speed)
    n = v.shape[-1]
    a_x = _grad(v, dt)
    a_y = v * _grad(h, dt)
    mag = torch.hypot(a_x, a_y)
    return {
        "lon_acc": savgol(a_x, n, 2),
        "lat_acc": savgol(a_y, n, 2),
        "jerk": savgol(savgol(mag, ACC_WINDOW, 2), n, 2, deriv=1, dt=dt),
        "lon_jerk": savgol(savgol(a_x, ACC_WINDOW, 2), n, 2, deriv=1, dt=dt),
        "yaw_acc": savgol(h, YAW_WINDOW, 3, deriv=2, dt=dt),
        "yaw_rate": savgol(h, YAW_WINDOW, 2, deriv=1, dt=dt),
    }


def comfortable(sig: dict[str, torch.Tensor], bounds: dict = COMFORT_BOUNDS) -> torch.Tensor:
    """[...] bool: every signal of :func:`motion_signals` stays strictly inside its bound over the last dim."""
    lo, hi = bounds["lon_acc"]
    ok = ((sig["lon_acc"] > lo) & (sig["lon_acc"] < hi)).all(-1)
    for key in ("lat_acc", "jerk", "lon_jerk", "yaw_acc", "yaw_rate"):
        ok &= (sig[key].abs() < bounds[key]).all(-1)
    return ok


def rear_ended(ego_pose: torch.Tensor, ego_length, ego_width, other_xy: torch.Tensor) -> torch.Tensor:
    """Whether an overlapping agent at ``other_xy`` [..., 2] sits behind the ego in its lane (not the ego's fault).

    ``ego_pose`` [..., 3] is (x, y, heading); the agent is behind when its centre is more than half an
    ego length behind the ego's centre along the ego's heading and within one ego width across it
    (the closed-loop score's at-fault rule).
    """
    c, s = torch.cos(ego_pose[..., 2]), torch.sin(ego_pose[..., 2])
    rel = other_xy - ego_pose[..., :2]
    lon = rel[..., 0] * c + rel[..., 1] * s
    lat = -rel[..., 0] * s + rel[..., 1] * c
    return (lon < -torch.as_tensor(ego_length) / 2) & (lat.abs() < torch.as_tensor(ego_width))
