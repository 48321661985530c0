"""The BEV scene with two plans as an SVG (ego frame: x forward to the right, y to the left up)."""

from __future__ import annotations

from html import escape

import numpy as np
from tensordict import TensorDict

from trajhf_rl.keys import SCENE

VIEW = (-20.0, 130.0, -14.0, 14.0)  # x_min, x_max, y_min, y_max in metres (4 s at 31 m/s fit ahead)
SCALE = 7.0  # pixels per metre


def _pt(x: float, y: float) -> tuple[float, float]:
    x0, _, _, y1 = VIEW
    return (x - x0) * SCALE, (y1 - y) * SCALE


def _poly(points: np.ndarray) -> str:
    return " ".join(f"{px:.1f},{py:.1f}" for px, py in (_pt(float(x), float(y)) for x, y in points))


def _box(x: float, y: float, h: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    dx = np.array([1, 1, -1, -1]) * length / 2
    dy = np.array([1, -1, -1, 1]) * width / 2
    return np.stack([x + dx * c - dy * s, y + dx * s + dy * c], 1)


def plan_speed(plan: np.ndarray, dt: float = 0.5) -> float:
    """Mean speed (m/s) of a plan [L, >=2] that starts at the ego (origin)."""
    p = np.concatenate([np.zeros((1, 2)), np.asarray(plan, float)[:, :2]])
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() / (dt * (len(p) - 1)))


def scene_svg(scene: TensorDict, plan_a: np.ndarray, plan_b: np.ndarray, colour_a: str, colour_b: str) -> str:
    """One scene (unbatched TensorDict) with plan A and plan B ([L, >=2] m, ego frame).

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> svg = scene_svg(empty_scenes(1)[0], np.ones((8, 2)), np.zeros((8, 2)), "#0072B2", "#D55E00")
        >>> svg.startswith("<svg") and "plan-a" in svg and "plan-b" in svg
        True
    """
    x0, x1, y0, y1 = VIEW
    w, h = (x1 - x0) * SCALE, (y1 - y0) * SCALE
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w:.0f} {h:.0f}" width="{w:.0f}" height="{h:.0f}" '
        'role="img" aria-label="bird\'s-eye view of the scene with two plans">',
        f'<rect width="{w:.0f}" height="{h:.0f}" fill="#3a3a3a"/>',
    ]
    lanes = scene.get(SCENE.lanes).numpy()
    lmask = scene.get(SCENE.lanes_mask).numpy()
    widths = scene.get(SCENE.lane_width).numpy()
    for lane, m, lw in zip(lanes, lmask, widths, strict=True):
        if m.sum() < 2:
            continue
        pts = _poly(lane[m])
        parts.append(
            f'<polyline points="{pts}" fill="none" stroke="#5a5a5a" stroke-width="{max(lw, 3.0) * SCALE:.1f}" '
            'stroke-linejoin="round"/>'
        )
    for lane, m in zip(lanes, lmask, strict=True):
        if m.sum() >= 2:
            parts.append(
                f'<polyline points="{_poly(lane[m])}" fill="none" stroke="#9a9a9a" stroke-width="1" '
                'stroke-dasharray="8 10"/>'
            )
    pose = scene.get(SCENE.agents_pose).numpy()
    size = scene.get(SCENE.agents_size).numpy()
    for (ax, ay, ah), (al, aw), m in zip(pose, size, scene.get(SCENE.agents_mask).numpy(), strict=True):
        if m:
            parts.append(f'<polygon points="{_poly(_box(ax, ay, ah, al, aw))}" fill="#bdbdbd" stroke="#222"/>')
    hist = scene.get(SCENE.ego_history).numpy()[scene.get(SCENE.ego_history_mask).numpy()]
    for hx, hy, _ in hist:
        px, py = _pt(hx, hy)
        parts.append(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="3" fill="#ffffff" opacity="0.6"/>')
    el, ew = scene.get(SCENE.ego_size).numpy()
    parts.append(f'<polygon points="{_poly(_box(0.0, 0.0, 0.0, el, ew))}" fill="#ffffff" stroke="#000"/>')
    # A: wide solid line with round markers, B: narrow dashed line with square markers (visible when they overlap)
    styles = (
        ("plan-a", plan_a, colour_a, 'stroke-width="6" opacity="0.85"', "circle"),
        ("plan-b", plan_b, colour_b, 'stroke-width="3" stroke-dasharray="10 6"', "square"),
    )
    for cls, plan, colour, stroke, marker in styles:
        p = np.concatenate([np.zeros((1, 2)), np.asarray(plan, float)[:, :2]])
        c = escape(colour)
        parts.append(
            f'<polyline class="{cls}" points="{_poly(p)}" fill="none" stroke="{c}" {stroke} '
            'stroke-linecap="round" stroke-linejoin="round"/>'
        )
        for qx, qy in p[1:]:
            px, py = _pt(qx, qy)
            if marker == "circle":
                parts.append(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="5.5" fill="{c}" stroke="#000"/>')
            else:
                parts.append(
                    f'<rect x="{px - 3.5:.1f}" y="{py - 3.5:.1f}" width="7" height="7" fill="{c}" stroke="#000"/>'
                )
    parts.append("</svg>")
    return "".join(parts)
