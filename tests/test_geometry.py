"""Closed-form checks of the shared driving geometry (boxes, lanes, motion signals)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trajhf_rl import geometry
from trajhf_rl.envs import closed_loop
from trajhf_rl.evaluation import pdms


def test_box_corners_closed_form_and_order() -> None:
    c = geometry.box_corners(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(math.pi / 2), 4.0, 2.0)
    # heading +y: front-left is at (x - w/2, y + l/2), front-right (x + w/2, y + l/2), ...
    expect = torch.tensor([[0.0, 4.0], [2.0, 4.0], [2.0, 0.0], [0.0, 0.0]])
    assert torch.allclose(c, expect, atol=1e-6)


def test_box_corners_broadcast_shapes() -> None:
    c = geometry.box_corners(torch.zeros(3, 5), torch.zeros(3, 5), torch.zeros(3, 5), torch.full((3, 1), 4.0), 2.0)
    assert c.shape == (3, 5, 4, 2)


def test_boxes_intersect_touching_and_apart() -> None:
    a = geometry.box_corners(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0), 4.0, 2.0)
    xs = torch.tensor([3.9, 4.0, 4.01, -4.01])
    b = geometry.box_corners(xs, torch.zeros(4), torch.zeros(4), 4.0, 2.0)
    assert geometry.boxes_intersect(a, b).tolist() == [True, True, False, False]


def test_boxes_intersect_separating_axis_beats_bounding_boxes() -> None:
    """A 45-degree square whose bounding box overlaps the unit square but whose edge separates them."""
    a = geometry.box_corners(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0), 2.0, 2.0)
    b = geometry.box_corners(torch.tensor([2.3, 1.5]), torch.tensor([2.3, 1.5]), torch.tensor(math.pi / 4), 2.0, 2.0)
    lo = b.amin(-2)
    assert bool((lo < 1.0).all())  # both bounding boxes reach into a
    # the edge x + y = 2.3 * 2 - sqrt(2) = 3.19 keeps a's corner (1, 1) out; at 1.5 it is 1.59 < 2
    assert geometry.boxes_intersect(a, b).tolist() == [False, True]


def test_numpy_wrappers_match_torch() -> None:
    rng = np.random.default_rng(0)
    x, y, h = rng.normal(0, 3, (3, 50))
    a = closed_loop.box_corners(0.0, 0.0, 0.3, 4.5, 1.9)
    b = closed_loop.box_corners(x, y, h, 4.5, 1.9)
    ta = geometry.box_corners(torch.tensor(0.0, dtype=torch.float64), 0.0, 0.3, 4.5, 1.9)
    tb = geometry.box_corners(torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(h), 4.5, 1.9)
    assert np.allclose(a, ta.numpy()) and np.allclose(b, tb.numpy())
    hit = closed_loop.boxes_intersect(a, b)
    assert hit.dtype == bool and hit.shape == (50,) and 0 < hit.sum() < 50
    assert (hit == geometry.boxes_intersect(ta, tb).numpy()).all()


def _straight_lane(x0: float, x1: float, y: float, n: int = 11) -> torch.Tensor:
    return torch.stack([torch.linspace(x0, x1, n), torch.full((n,), y)], -1)


def test_on_any_lane_width_and_end_margin() -> None:
    lanes = torch.stack([_straight_lane(0, 100, 0.0), _straight_lane(0, 100, 4.0)])[None]  # [1, 2, 11, 2]
    mask = torch.ones(1, 2, 11, dtype=torch.bool)
    width = torch.tensor([[4.0, 4.0]])
    pts = torch.tensor([[[50.0, 1.9], [50.0, 5.9], [50.0, 6.1], [50.0, -2.1], [-4.9, 0.0], [-5.1, 0.0], [104.0, 3.0]]])
    assert geometry.on_any_lane(pts, lanes, mask, width).tolist() == [[True, True, False, False, True, False, True]]
    # a narrower second lane: 5.9 is now off it
    assert not geometry.on_any_lane(pts, lanes, mask, torch.tensor([[4.0, 3.0]]))[0, 1]


def test_on_any_lane_open_ends_only_at_the_crop_box() -> None:
    cut = _straight_lane(-30, 90, 0.0)  # cut by the crop box at both ends: the road goes on
    merge = _straight_lane(-30, 50, 4.0)  # ends inside the box: a merge lane's end
    lanes = torch.stack([cut, merge])[None]
    mask = torch.ones(1, 2, 11, dtype=torch.bool)
    width = torch.tensor([[4.0, 4.0]])
    pts = torch.tensor([[[200.0, 0.0], [-100.0, 0.0], [60.0, 4.0], [54.0, 4.0]]])
    closed = geometry.on_any_lane(pts, lanes, mask, width)
    opened = geometry.on_any_lane(pts, lanes, mask, width, open_x=(-25.0, 85.0))
    assert closed.tolist() == [[False, False, False, True]]
    assert opened.tolist() == [[True, True, False, True]]


def test_on_any_lane_ignores_masked_points_and_follows_a_diagonal() -> None:
    s = torch.linspace(0, 50, 11)
    diag = torch.stack([s, s], -1) / math.sqrt(2)  # 45 degrees, 50 m long
    lanes = diag[None, None]
    mask = torch.ones(1, 1, 11, dtype=torch.bool)
    mask[0, 0, 6:] = False  # only the first 25 m are valid
    normal = torch.tensor([-1.0, 1.0]) / math.sqrt(2)
    on = diag[3] + 1.9 * normal
    off = diag[3] + 2.1 * normal
    beyond = diag[9]  # 45 m along, past the valid 25 m + 5 m margin
    pts = torch.stack([on, off, beyond])[None]
    on_lane = geometry.on_any_lane(pts, lanes, mask, torch.tensor([[4.0]]), end_margin=5.0)
    assert on_lane.tolist() == [[True, False, False]]


def test_on_any_lane_rejects_bad_shapes() -> None:
    mask = torch.ones(1, 1, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"points must be \[B, M, 2\]"):
        geometry.on_any_lane(torch.zeros(4, 2), torch.zeros(1, 1, 3, 2), mask, torch.ones(1, 1))
    with pytest.raises(ValueError, match=r"lanes must be \[B, P, S, 2\]"):
        geometry.on_any_lane(torch.zeros(1, 4, 2), torch.zeros(1, 3, 2), torch.ones(1, 3, dtype=bool), torch.ones(1, 1))


def test_unwrap_matches_numpy() -> None:
    rng = np.random.default_rng(1)
    a = np.cumsum(rng.normal(0, 1.5, (4, 60)), -1)
    wrapped = (a + np.pi) % (2 * np.pi) - np.pi
    assert np.allclose(geometry.unwrap(torch.from_numpy(wrapped)).numpy(), np.unwrap(wrapped, axis=-1))


def test_motion_signals_closed_forms() -> None:
    dt = 0.1
    t = torch.arange(40, dtype=torch.float64) * dt
    # a circle at 10 m/s and 0.2 rad/s: lateral acceleration v * omega = 2, the rest zero
    sig = geometry.motion_signals(0.2 * t, torch.full_like(t, 10.0), dt)
    assert torch.allclose(sig["yaw_rate"], torch.full_like(t, 0.2))
    assert torch.allclose(sig["lat_acc"], torch.full_like(t, 2.0))
    assert torch.allclose(sig["lon_acc"], torch.zeros_like(t)) and torch.allclose(sig["jerk"], torch.zeros_like(t))
    # speed v = 1.5 t^2: acceleration 3 t, jerk 3 (the fits keep polynomials of their degree exactly)
    sig = geometry.motion_signals(0 * t, 1.5 * t**2, dt)
    assert torch.allclose(sig["lon_acc"], 3 * t, atol=1e-9)
    assert torch.allclose(sig["lon_jerk"], torch.full_like(t, 3.0), atol=1e-9)
    assert torch.allclose(sig["jerk"], torch.full_like(t, 3.0), atol=1e-9)  # the magnitude's derivative
    # a heading h = 0.1 t^3: yaw rate 0.3 t^2 and yaw acceleration 0.6 t, exactly (cubic fit over 5 frames)
    sig = geometry.motion_signals(0.1 * t**3, torch.full_like(t, 10.0), dt)
    assert torch.allclose(sig["yaw_acc"], 0.6 * t, atol=1e-9)
    # the 5-point quadratic derivative of t^3 is 3 t^2 + 3.4 dt^2 (sum k (t + k dt)^3 / (10 dt), k = -2..2)
    assert torch.allclose(sig["yaw_rate"][2:-2], 0.1 * (3 * t[2:-2] ** 2 + 3.4 * dt**2), atol=1e-9)
    # one frame: all zeros
    assert all(float(v.abs().sum()) == 0 for v in geometry.motion_signals(t[:1], t[:1], dt).values())


def test_savgol_matches_the_closed_form_filters() -> None:
    # the classic coefficients (Savitzky & Golay 1964): quadratic smoothing over 5 points, (-3, 12, 17, 12, -3) / 35,
    # and its first derivative, (-2, -1, 0, 1, 2) / 10
    impulse = torch.zeros(9, dtype=torch.float64)
    impulse[4] = 1.0
    smooth = geometry.savgol(impulse, 5, 2)
    assert torch.allclose(smooth[2:7] * 35, torch.tensor([-3.0, 12, 17, 12, -3], dtype=torch.float64))
    slope = geometry.savgol(impulse, 5, 2, deriv=1)
    assert torch.allclose(slope[2:7] * 10, torch.tensor([2.0, 1, 0, -1, -2], dtype=torch.float64))
    # a window as long as the signal is one least-squares fit: the values of np.polyfit's quadratic
    rng = np.random.default_rng(0)
    y = rng.normal(size=12)
    fit = np.polyval(np.polyfit(np.arange(12.0), y, 2), np.arange(12.0))
    assert np.allclose(geometry.savgol(torch.from_numpy(y), 12, 2).numpy(), fit)
    # the ends use the window shifted inside: still exact on a quadratic, with derivatives scaled by dt
    t = torch.arange(7, dtype=torch.float64) * 0.5
    assert torch.allclose(geometry.savgol(t**2, 5, 2, deriv=1, dt=0.5), 2 * t)
    assert torch.allclose(geometry.savgol(t**2, 5, 2, deriv=2, dt=0.5), torch.full_like(t, 2.0))
    assert geometry.savgol(t[:1], 5, 2, deriv=1).tolist() == [0.0]  # one frame has no derivative
    # smoothing shrinks noise
    noise = torch.from_numpy(rng.normal(size=400))
    assert geometry.savgol(noise, 15, 2).std() < 0.5 * noise.std()


def test_comfortable_bounds_are_strict_per_signal() -> None:
    f = torch.zeros(2, 5)

    def sig(**kv):
        out = {k: f.clone() for k in geometry.COMFORT_BOUNDS}
        for k, v in kv.items():
            out[k][0] = v
        return out

    assert geometry.comfortable(sig()).tolist() == [True, True]
    assert geometry.comfortable(sig(lon_acc=2.39)).tolist() == [True, True]
    assert geometry.comfortable(sig(lon_acc=2.40)).tolist() == [False, True]
    assert geometry.comfortable(sig(lon_acc=-4.06)).tolist() == [False, True]
    for key, bound in geometry.COMFORT_BOUNDS.items():
        if key == "lon_acc":
            continue
        assert geometry.comfortable(sig(**{key: -bound - 1e-3})).tolist() == [False, True], key
        assert geometry.comfortable(sig(**{key: bound - 1e-3})).tolist() == [True, True], key


def test_pdms_wrappers_agree_with_geometry() -> None:
    f = np.arange(30) * 0.1
    ego = np.stack([10 * f, 0 * f, 0.3 * f, 10 + 1.0 * f], -1)
    sig = pdms.motion_signals(ego, 0.1)
    assert set(sig) == set(geometry.COMFORT_BOUNDS)
    assert np.allclose(sig["lon_acc"], 1.0) and np.allclose(sig["yaw_rate"], 0.3)
    assert pdms.comfortable(sig) is True
    ego[:, 2] = 1.0 * f  # yaw rate 1.0 > 0.95
    assert pdms.comfortable(pdms.motion_signals(ego, 0.1)) is False


def test_rear_ended_only_behind_in_the_lane() -> None:
    pose = torch.tensor([0.0, 0.0, 0.0])
    others = torch.tensor([[-4.0, 0.0], [-2.0, 0.0], [4.0, 0.0], [-4.0, 2.5], [-4.0, -1.5]])
    assert geometry.rear_ended(pose, 5.0, 2.0, others).tolist() == [True, False, False, False, True]
    # rotated ego: behind is along -heading
    pose = torch.tensor([0.0, 0.0, math.pi / 2])
    assert geometry.rear_ended(pose, 5.0, 2.0, torch.tensor([[0.0, -4.0], [-4.0, 0.0]])).tolist() == [True, False]
