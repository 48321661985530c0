"""Scenes from highway-env with the ego driven by IDM/MOBIL from a style profile.

One episode: reset the scenario with a seed, replace the ego by a vehicle of the style's
``IDMVehicle`` subclass, simulate at the suite's frequency (pruning far vehicles), record every
vehicle's track, and cut ``scenes_per_episode`` scenes at ``warmup_s + i * scene_stride_s``.
Episodes are seeded by ``seed + episode index``, so results do not depend on the worker count.

**Switch episodes** (a style written ``history>future``, e.g. ``normal>aggressive``): the ego is
driven by the *history* profile through the whole episode; at every scene frame the simulator is
forked and the ego of the fork drives the *future* profile for the next 4 s. The scene keeps the
history-profile past (what the planner observes) and takes the fork's ego trajectory as its
``future``; the history profile's own continuation becomes ``pref.counterfactual_future`` (the
normal counterfactual of preference mining). The style is then a minor mode of the futures given
a normal-looking observation: the paper's data setting (docs/data.md). The agents' futures stay
those of the unforked world.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile
from trajhf_rl.data.recording import Lane, Recording, extract_scene, scene_frames_available, to_ego_frame, wrap_angle
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.keys import PREF, SCENE

log = logging.getLogger(__name__)

_LANE_STEP = 4.0  # m between sampled lane points


@dataclass(frozen=True)
class EpisodeSpec:
    """What one worker task simulates."""

    episode: int
    seed: int
    style: StyleProfile
    style_index: int
    suite: ScenarioSuite
    prune: bool = True
    counterfactual: StyleProfile | None = None  # also roll the same situation out with this profile
    history: StyleProfile | None = None  # switch episode: this profile drives; ``style`` drives each scene's future


def lane_geometry(road, x_lo: float, x_hi: float) -> list[Lane]:
    lanes = []
    for lane in road.network.lanes_list():
        if lane.length > 2000:  # long straight lanes: sample the episode's window only
            s_lo = max(0.0, lane.local_coordinates(np.array([x_lo, 0.0]))[0])
            s_hi = min(lane.length, lane.local_coordinates(np.array([x_hi, 0.0]))[0])
        else:
            s_lo, s_hi = 0.0, lane.length
        if s_hi - s_lo < 1.0:
            continue
        s = np.linspace(s_lo, s_hi, max(2, int((s_hi - s_lo) / _LANE_STEP) + 1))
        centre = np.array([lane.position(si, 0.0) for si in s])
        width = float(np.mean([lane.width_at(si) for si in s]))
        lanes.append(Lane(centre=centre, width=width))
    return lanes


def make_env(suite: ScenarioSuite, seed: int):
    """The suite's highway-env environment, reset with ``seed`` (we step its road ourselves)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    cfg = dict(suite.config)
    cfg["simulation_frequency"] = suite.simulation_frequency
    cfg["policy_frequency"] = 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(suite.env_id, config=cfg, render_mode=None)
        env.reset(seed=seed)
    return env


def install_ego(env, profile: StyleProfile):
    """Replace the env's ego by a vehicle of the profile's IDM/MOBIL class; return (road, ego)."""
    u = env.unwrapped
    road, old = u.road, u.vehicle
    ego = profile.vehicle_class().create_from(old)
    ego.target_speed = profile.target_speed
    road.vehicles[road.vehicles.index(old)] = ego
    u.controlled_vehicles[0] = ego
    return road, ego


def prune_vehicles(road, ego, window: dict | None) -> None:
    """Drop the vehicles outside ``window`` = {behind, ahead} metres around the ego (None: keep all)."""
    if window:
        ex = ego.position[0]
        road.vehicles = [
            v for v in road.vehicles if v is ego or (-window["behind"] <= v.position[0] - ex <= window["ahead"])
        ]


def simulate_episode(spec: EpisodeSpec) -> Recording | None:
    """Run one episode and return its recording (None when the ego crashed before any scene)."""
    suite = spec.suite
    env = make_env(suite, spec.seed)
    road, ego = install_ego(env, spec.history or spec.style)
    dt = 1.0 / suite.simulation_frequency
    t_end = suite.warmup_s + suite.scene_stride_s * (suite.scenes_per_episode - 1) + 4.0
    n_frames = int(round(t_end / dt)) + 1
    prune_cfg = suite.prune if (spec.prune and suite.prune) else None
    tracks: dict[int, dict] = {}
    order: list[int] = []
    x_lo, x_hi = float(ego.position[0]), float(ego.position[0])

    def record(f: int) -> None:
        for v in road.vehicles:
            k = id(v)
            if k not in tracks:
                tracks[k] = {"first": f, "rows": [], "size": (float(v.LENGTH), float(v.WIDTH))}
                order.append(k)
            tr = tracks[k]
            acc = float(v.action.get("acceleration", 0.0)) if isinstance(v.action, dict) else 0.0
            tr["rows"].append((f, v.position[0], v.position[1], v.heading, v.speed, acc))

    def prune() -> None:
        prune_vehicles(road, ego, prune_cfg)

    prune()
    ego_idx_key = id(ego)
    crashed_at = None
    scene_frames = {
        int(round((suite.warmup_s + i * suite.scene_stride_s) / dt)) for i in range(suite.scenes_per_episode)
    }
    counterfactuals: dict[int, np.ndarray] = {}
    fork = spec.style if spec.history is not None else spec.counterfactual  # the profile of the forked ego
    cf_cls = fork.vehicle_class() if fork is not None else None
    for f in range(n_frames):
        if f > 0:
            road.act()
            road.step(dt)
            if f % suite.simulation_frequency == 0:
                prune()
        record(f)
        if cf_cls is not None and f in scene_frames:
            counterfactuals[f] = _counterfactual(road, ego, cf_cls, fork.target_speed, dt)
        x_lo, x_hi = min(x_lo, ego.position[0]), max(x_hi, ego.position[0])
        if ego.crashed and crashed_at is None:
            crashed_at = f
            break
    env.close()
    a = len(order)
    nf = f + 1
    xy = np.zeros((a, nf, 2))
    heading = np.zeros((a, nf))
    speed = np.zeros((a, nf))
    acc = np.zeros((a, nf))
    valid = np.zeros((a, nf), bool)
    size = np.zeros((a, 2))
    ego_row = 0
    for i, k in enumerate(order):
        rows = np.array(tracks[k]["rows"])
        fr = rows[:, 0].astype(int)
        xy[i, fr] = rows[:, 1:3]
        heading[i, fr], speed[i, fr], acc[i, fr] = rows[:, 3], rows[:, 4], rows[:, 5]
        valid[i, fr] = True
        size[i] = tracks[k]["size"]
        if k == ego_idx_key:
            ego_row = i
    # ego first
    perm = np.r_[ego_row, np.delete(np.arange(a), ego_row)]
    rec = Recording(
        name=f"{suite.name}-{spec.style.name}-ep{spec.episode}",
        dt=dt,
        xy=xy[perm],
        heading=heading[perm],
        speed=speed[perm],
        acc=acc[perm],
        valid=valid[perm],
        size=size[perm],
        lanes=lane_geometry(road, x_lo - 150.0, x_hi + 250.0),
    )
    rec.crashed_at = crashed_at  # type: ignore[attr-defined]
    rec.counterfactuals = counterfactuals  # type: ignore[attr-defined]
    return rec


def _counterfactual(road, ego, cls, target_speed: float, dt: float, horizon_s: float = 4.0) -> np.ndarray:
    """The ego's next ``horizon_s`` seconds if it were driven by ``cls`` from now: [8, 3] world (x, y, heading)."""
    import copy

    idx = road.vehicles.index(ego)
    twin = copy.deepcopy(road)
    ego_c = twin.vehicles[idx]
    ego_c.__class__ = cls
    ego_c.target_speed = target_speed
    stride = int(round(0.5 / dt))
    out = []
    for f in range(1, int(round(horizon_s / dt)) + 1):
        twin.act()
        twin.step(dt)
        if f % stride == 0:
            out.append((ego_c.position[0], ego_c.position[1], ego_c.heading))
    return np.asarray(out)


def episode_scenes(spec: EpisodeSpec, schema: SceneSchema) -> list[dict]:
    """Simulate one episode and cut its scenes (dicts of numpy arrays keyed by schema key)."""
    rec = simulate_episode(spec)
    out = []
    suite = spec.suite
    for i in range(suite.scenes_per_episode):
        t0 = suite.warmup_s + i * suite.scene_stride_s
        f0 = int(round(t0 / rec.dt))
        if not scene_frames_available(rec, 0, f0, schema, min_history=schema.history):
            continue
        s = extract_scene(rec, 0, f0, schema)
        if f0 in getattr(rec, "counterfactuals", {}):
            cf = rec.counterfactuals[f0]
            origin, h0 = rec.xy[0, f0], float(rec.heading[0, f0])
            local = np.concatenate([to_ego_frame(cf[:, :2], origin, h0), wrap_angle(cf[:, 2:3] - h0)], 1)
            if spec.history is not None:  # switch: the fork is the styled future, the recording the counterfactual
                s[PREF.counterfactual] = s[SCENE.future].copy()
                s[SCENE.future] = local.astype(np.float32)
            else:
                s[PREF.counterfactual] = local.astype(np.float32)
        elif spec.history is not None:
            continue  # no fork at this frame (e.g. the ego crashed): no styled future
        s[SCENE.style] = np.int64(spec.style_index)
        s[SCENE.source] = np.int64(0)
        s[SCENE.recording_id] = np.int64(spec.episode)
        s[SCENE.time] = np.float32(t0)
        out.append(s)
    return out


def _worker(args: tuple[list[EpisodeSpec], SceneSchema]) -> list[dict]:
    specs, schema = args
    out = []
    for spec in specs:
        out.extend(episode_scenes(spec, schema))
    return out


def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    logging.getLogger("highway_env").setLevel(logging.ERROR)


def split_switch(name: str) -> tuple[str | None, str]:
    """``"normal>aggressive"`` -> ("normal", "aggressive") (history profile, future profile); ``"aggressive"`` ->
    (None, "aggressive").

    Examples:
        >>> split_switch("normal>aggressive"), split_switch("defensive")
        (('normal', 'aggressive'), (None, 'defensive'))
    """
    hist, sep, fut = name.partition(">")
    if not sep:
        return None, name
    if not hist.strip() or not fut.strip() or ">" in fut:
        raise ValueError(f"switch style {name!r}: expected 'HISTORY>FUTURE', e.g. 'normal>aggressive'")
    return hist.strip(), fut.strip()


def parse_style_mixture(spec: str) -> list[tuple[str, float]]:
    """``"normal:0.7,aggressive:0.15,defensive:0.15"`` -> [(name, weight)]; ``"aggressive"`` -> [(aggressive, 1)].

    A name may be a switch ``HISTORY>FUTURE`` (``"normal:0.7,normal>aggressive:0.15"``)."""
    out = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        name, _, w = part.partition(":")
        try:
            weight = float(w) if w else 1.0
        except ValueError as e:
            raise ValueError(f"style mixture '{spec}': weight of '{name}' is not a number: {w!r}") from e
        if weight <= 0:
            raise ValueError(f"style mixture '{spec}': weight of '{name}' must be > 0")
        out.append((name, weight))
    if not out:
        raise ValueError("empty style specification")
    return out


def generate_highway(
    styles: list[tuple[StyleProfile, float]] | list[tuple[StyleProfile, float, StyleProfile | None]],
    suite: ScenarioSuite,
    num_scenes: int,
    *,
    seed: int = 0,
    workers: int = 1,
    schema: SceneSchema | None = None,
    prune: bool = True,
    progress: bool = True,
    counterfactual: StyleProfile | None = None,
) -> tuple[list[dict], dict]:
    """Generate at least ``num_scenes`` scenes (trimmed to exactly that many).

    ``styles``: profiles with mixture weights, optionally with a third entry, the history profile of
    a switch episode (module docstring); each episode's style is drawn from them with a generator
    seeded by ``seed``. Returns the scenes and generation metadata for the card.
    """
    schema = schema or SceneSchema()
    styles = [(e[0], e[1], e[2] if len(e) > 2 else None) for e in styles]
    weights = np.array([w for _, w, _ in styles], dtype=float)
    weights /= weights.sum()
    rng = np.random.default_rng(seed)
    per_ep = suite.scenes_per_episode
    n_eps = int(np.ceil(num_scenes / per_ep * 1.08)) + 2  # a margin for crashed episodes
    choice = rng.choice(len(styles), size=n_eps, p=weights)
    specs = [
        EpisodeSpec(
            episode=e,
            seed=seed * 1_000_003 + e,
            style=styles[c][0],
            style_index=int(c),
            suite=suite,
            prune=prune,
            counterfactual=counterfactual,
            history=styles[c][2],
        )
        for e, c in enumerate(choice)
    ]
    chunk = 4
    tasks = [(specs[i : i + chunk], schema) for i in range(0, len(specs), chunk)]
    scenes: list[dict] = []
    bar = tqdm(total=num_scenes, desc=f"highway {suite.name}", unit="scene", disable=not progress)
    if workers <= 1:
        _init_worker()
        it = map(_worker, tasks)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"), initializer=_init_worker)
        it = pool.map(_worker, tasks)
    try:
        for res in it:
            scenes.extend(res)
            bar.update(min(len(res), max(0, num_scenes - bar.n)))
            if len(scenes) >= num_scenes:
                break
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    if len(scenes) < num_scenes:
        raise RuntimeError(f"only {len(scenes)} of {num_scenes} scenes could be generated (crashed episodes)")
    scenes = scenes[:num_scenes]
    meta = {
        "suite": suite.to_dict(),
        "styles": [p.name if h is None else f"{h.name}>{p.name}" for p, _, h in styles],
        "style_profiles": [p.to_dict() for p, _, _ in styles],
        "history_profiles": [None if h is None else h.to_dict() for _, _, h in styles],
        "style_weights": weights.tolist(),
        "seed": seed,
        "episodes": len({int(s[SCENE.recording_id]) for s in scenes}),
        "pruned": prune,
        "counterfactual": counterfactual.name if counterfactual is not None else None,
        "switch": any(h is not None for _, _, h in styles),
    }
    return scenes, meta
