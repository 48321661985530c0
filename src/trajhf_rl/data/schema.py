"""The scene schema: one TensorDict layout for a batch of scenes, and its validation.

Frames and units: every position is in the *current ego frame* (origin at the ego's centre at
t = 0, x forward along its heading, y to the left), metres; headings in radians relative to the
ego heading; speeds in m/s; time in seconds. The future is ``L = 8`` poses at 0.5 s spacing
(0.5 s .. 4.0 s); the history is ``H = 4`` poses at 0.5 s spacing (-2.0 s .. -0.5 s).

BEV raster channels (uint8, 0..255): 0 drivable area, 1 lane centrelines, 2 agent occupancy,
3 agent speed (``speed / RASTER_SPEED_SCALE * 255``, clipped), 4 ego occupancy. Rows run along
+x (row 0 is the farthest ahead), columns along +y (column 0 is the leftmost).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDict

from trajhf_rl.keys import SCENE, NestedKey

SCHEMA_VERSION = 1
RASTER_CHANNELS = ("drivable", "centreline", "agents", "agent_speed", "ego")
RASTER_SPEED_SCALE = 40.0  # m/s mapped to 255


class SchemaError(ValueError):
    """A scene batch does not follow the schema; the message names the key and index."""


@dataclass(frozen=True)
class RasterConfig:
    """BEV raster geometry.

    ``rows`` cells along +x from ``x_max`` down to ``x_max - rows * resolution``; ``cols``
    cells along y centred on the ego.

    Examples:
        >>> RasterConfig().extent
        (-20.0, 80.0, -20.0, 20.0)
    """

    rows: int = 80
    cols: int = 32
    resolution: float = 1.25  # m per cell
    x_behind: float = 20.0  # m of road behind the ego

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres, ego frame."""
        x_min = -self.x_behind
        x_max = x_min + self.rows * self.resolution
        half = self.cols * self.resolution / 2
        return (x_min, x_max, -half, half)


@dataclass(frozen=True)
class SceneSchema:
    """Sizes of the variable dimensions of a scene.

    Examples:
        >>> schema = SceneSchema()
        >>> schema.shapes()["future"]
        (8, 3)
    """

    history: int = 4
    future: int = 8
    dt: float = 0.5
    max_agents: int = 16
    max_lanes: int = 8
    lane_points: int = 24
    raster: RasterConfig = field(default_factory=RasterConfig)
    version: int = SCHEMA_VERSION

    def shapes(self) -> dict[NestedKey, tuple[int, ...]]:
        """Per-scene shape of every key."""
        n, p, s, r = self.max_agents, self.max_lanes, self.lane_points, self.raster
        return {
            SCENE.ego_state: (3,),
            SCENE.ego_size: (2,),
            SCENE.ego_history: (self.history, 3),
            SCENE.ego_history_mask: (self.history,),
            SCENE.agents_pose: (n, 3),
            SCENE.agents_velocity: (n, 2),
            SCENE.agents_size: (n, 2),
            SCENE.agents_mask: (n,),
            SCENE.agents_future: (n, self.future, 2),
            SCENE.agents_future_mask: (n, self.future),
            SCENE.lanes: (p, s, 2),
            SCENE.lanes_mask: (p, s),
            SCENE.lane_width: (p,),
            SCENE.bev: (len(RASTER_CHANNELS), r.rows, r.cols),
            SCENE.future: (self.future, 3),
            SCENE.style: (),
            SCENE.source: (),
            SCENE.scene_id: (),
            SCENE.recording_id: (),
            SCENE.time: (),
        }

    def dtypes(self) -> dict[NestedKey, torch.dtype]:
        """dtype of every key."""
        out: dict[NestedKey, torch.dtype] = {}
        for key in self.shapes():
            out[key] = torch.float32
        for key in (SCENE.ego_history_mask, SCENE.agents_mask, SCENE.agents_future_mask, SCENE.lanes_mask):
            out[key] = torch.bool
        for key in (SCENE.style, SCENE.source, SCENE.scene_id, SCENE.recording_id):
            out[key] = torch.int64
        out[SCENE.bev] = torch.uint8
        return out

    def to_dict(self) -> dict:
        """JSON-serialisable form (stored in dataset cards and checkpoints)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SceneSchema:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["raster"] = RasterConfig(**d.get("raster", {}))
        return cls(**d)


# Plausibility bounds (inclusive) for float keys: (low, high). Masked-out entries are not checked.
_RANGES: dict[NestedKey, tuple[float, float]] = {
    SCENE.ego_size: (0.5, 30.0),
    SCENE.ego_history: (-300.0, 300.0),
    SCENE.agents_pose: (-500.0, 500.0),
    SCENE.agents_velocity: (-80.0, 80.0),
    SCENE.agents_size: (0.1, 30.0),
    SCENE.agents_future: (-800.0, 800.0),
    SCENE.lanes: (-500.0, 500.0),
    SCENE.lane_width: (0.0, 20.0),
    SCENE.future: (-300.0, 300.0),
    SCENE.time: (0.0, 1e7),
}
_EGO_STATE_RANGES = ((0.0, 70.0), (-15.0, 15.0), (-3.0, 3.0))  # speed, acceleration, yaw rate
_MASKS: dict[NestedKey, NestedKey] = {
    SCENE.ego_history: SCENE.ego_history_mask,
    SCENE.agents_pose: SCENE.agents_mask,
    SCENE.agents_velocity: SCENE.agents_mask,
    SCENE.agents_size: SCENE.agents_mask,
    SCENE.agents_future: SCENE.agents_future_mask,
    SCENE.lanes: SCENE.lanes_mask,
}


def _name(key: NestedKey) -> str:
    return ".".join(key) if isinstance(key, tuple) else key


def _first_bad(bad: torch.Tensor, batch_ndim: int) -> str:
    idx = bad.nonzero()[0].tolist()
    return f"batch index {tuple(idx[:batch_ndim])}, element {tuple(idx[batch_ndim:])}"


def _masked(td: TensorDict, key: NestedKey, flags: torch.Tensor) -> torch.Tensor:
    """Keep only the flags of valid (unmasked) entries of ``key``."""
    if key not in _MASKS:
        return flags
    mask = td.get(_MASKS[key])
    while mask.ndim < flags.ndim:
        mask = mask.unsqueeze(-1)
    return flags & mask.expand_as(flags)


def validate(td: TensorDict, schema: SceneSchema | None = None, *, where: str = "") -> TensorDict:
    """Check that ``td`` is a batch of scenes following ``schema``; return it unchanged.

    Raises :class:`SchemaError` naming the key, the offending index and what was expected for a
    missing key, a wrong shape or dtype, NaN/inf, or an out-of-range value.

    Examples:
        >>> from trajhf_rl.data.schema import SceneSchema, empty_scenes, validate
        >>> td = empty_scenes(2)
        >>> _ = validate(td)
        >>> td["future"][1, 3, 0] = float("nan")
        >>> validate(td)
        Traceback (most recent call last):
        ...
        trajhf_rl.data.schema.SchemaError: key 'future': non-finite value at batch index (1,), element (3, 0)
    """
    schema = schema or SceneSchema()
    prefix = f"{where}: " if where else ""
    batch = tuple(td.batch_size)
    nb = len(batch)
    dtypes = schema.dtypes()
    keys = set(td.keys(include_nested=True, leaves_only=True))
    for key, shape in schema.shapes().items():
        name = _name(key)
        if key not in keys:
            raise SchemaError(f"{prefix}missing key '{name}' (expected shape {batch + shape}, {dtypes[key]})")
        value = td.get(key)
        if tuple(value.shape) != batch + shape:
            raise SchemaError(
                f"{prefix}key '{name}': shape {tuple(value.shape)}, expected {batch + shape} "
                f"(batch {batch} + per-scene {shape})"
            )
        if value.dtype != dtypes[key]:
            raise SchemaError(f"{prefix}key '{name}': dtype {value.dtype}, expected {dtypes[key]}")
    for key in schema.shapes():
        name = _name(key)
        value = td.get(key)
        if value.is_floating_point():
            bad = _masked(td, key, ~torch.isfinite(value))
            if bad.any():
                raise SchemaError(f"{prefix}key '{name}': non-finite value at {_first_bad(bad, nb)}")
    checks: list[tuple[NestedKey, torch.Tensor, float, float]] = []
    for key, (lo, hi) in _RANGES.items():
        checks.append((key, td.get(key), lo, hi))
    state = td.get(SCENE.ego_state)
    for i, (lo, hi) in enumerate(_EGO_STATE_RANGES):
        checks.append((SCENE.ego_state, state[..., i : i + 1], lo, hi))
    for key, value, lo, hi in checks:
        out = _masked(td, key, (value < lo) | (value > hi))
        if out.any():
            idx = out.nonzero()[0]
            v = value[tuple(idx.tolist())].item()
            raise SchemaError(
                f"{prefix}key '{_name(key)}': value {v:.4g} out of range [{lo}, {hi}] at {_first_bad(out, nb)}"
            )
    src = td.get(SCENE.source)
    if ((src < 0) | (src >= 2)).any():
        raise SchemaError(
            f"{prefix}key 'source': expected 0 (highway) or 1 (commonroad) at {_first_bad((src < 0) | (src >= 2), nb)}"
        )
    if not math.isclose(schema.dt, 0.5):
        raise SchemaError(f"{prefix}schema dt {schema.dt}, expected 0.5 s")
    return td


def empty_scenes(batch: int, schema: SceneSchema | None = None) -> TensorDict:
    """A batch of ``batch`` all-zero scenes with every key of the schema (masks False).

    Examples:
        >>> empty_scenes(3)["future"].shape
        torch.Size([3, 8, 3])
    """
    schema = schema or SceneSchema()
    dtypes = schema.dtypes()
    td = TensorDict({}, batch_size=[batch])
    for key, shape in schema.shapes().items():
        td.set(key, torch.zeros((batch, *shape), dtype=dtypes[key]))
    td.set(SCENE.ego_size, torch.tensor([4.8, 2.0]).expand(batch, 2).clone())
    return td
