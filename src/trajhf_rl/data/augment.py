"""Scene augmentation: the lateral mirror.

Mirroring a scene across the ego's longitudinal axis (y -> -y, headings and yaw rates negated,
the BEV raster's columns reversed) gives another physically valid scene with the same speeds,
accelerations, headways and gaps: every style statistic except the side of a lane change is
unchanged. Small preference sets (about a hundred recorded scenes per style) use it to double
their training pairs (``reward_model.mirror`` in the reward-model recipe).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from trajhf_rl.keys import PREF, SCENE, TRAJECTORY_KEY, NestedKey

# keys whose last dimension is (x, y[, heading]) in the ego frame
_POSES: tuple[NestedKey, ...] = (
    SCENE.ego_history,
    SCENE.agents_pose,
    SCENE.future,
    PREF.counterfactual,
    PREF.chosen,
    PREF.rejected,
    PREF.raw,
    TRAJECTORY_KEY,
)
_XY: tuple[NestedKey, ...] = (SCENE.agents_velocity, SCENE.agents_future, SCENE.lanes)


def mirror_scenes(td: TensorDict) -> TensorDict:
    """The lateral mirror of a batch of scenes (and of any pairs or trajectories they carry).

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> td = empty_scenes(1)
        >>> td["future"][0, :, 1] = 1.0
        >>> mirror_scenes(td)["future"][0, 0, 1].item()
        -1.0
    """
    out = td.clone()
    keys = set(td.keys(include_nested=True, leaves_only=True))
    for key in _POSES + _XY:
        if key not in keys:
            continue
        v = out.get(key).clone()
        v[..., 1] = -v[..., 1]
        if key in _POSES and v.shape[-1] >= 3:
            v[..., 2] = -v[..., 2]
        out.set(key, v)
    if SCENE.ego_state in keys:
        s = out.get(SCENE.ego_state).clone()
        s[..., 2] = -s[..., 2]  # yaw rate
        out.set(SCENE.ego_state, s)
    if SCENE.bev in keys:  # columns run from the left edge to the right edge of a lateral extent centred on the ego
        out.set(SCENE.bev, torch.flip(out.get(SCENE.bev), dims=(-1,)))
    return out
