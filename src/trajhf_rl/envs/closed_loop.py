"""Closed-loop driving in highway-env with a planner in the loop.

At every replanning step (``replan_hz``, 1-2 Hz) the ego's surroundings are cut into a scene
in the planner's schema (the same :func:`~trajhf_rl.data.recording.extract_scene` as the
datasets, over the last 2 s of recorded tracks), the planner plans 4 s ahead, and a
:class:`PlanTracker` (pure pursuit on the planned path, a speed loop on the planned speed
profile, jerk- and steering-rate limits) tracks the plan at the simulation frequency until the
next replan. Every simulation frame is logged (:class:`EpisodeLog`) for the PDMS-style score
in :mod:`trajhf_rl.evaluation.pdms`.

The first ``suite.warmup_s`` seconds the ego is driven by the ``normal`` IDM/MOBIL profile
(this gives the planner its 2 s of history). The reference driver of the EP sub-score is the
same profile driving the same seeded episode the whole time (:func:`reference_rollout`), so
planner and reference are identical until the planner takes over.

Episodes are seeded: the same seed gives the same traffic, and with a deterministic planner
(fixed sampling generator) the same episode.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from trajhf_rl import geometry
from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.highway import install_ego, lane_geometry, make_env, prune_vehicles
from trajhf_rl.data.profiles import ScenarioSuite, StyleProfile
from trajhf_rl.data.recording import Recording, extract_scene, wrap_angle
from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.keys import SCENE

# ----------------------------------------------------------------------------- geometry


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners [..., 4, 2] of oriented boxes centred at (x, y) (numpy; :func:`trajhf_rl.geometry.box_corners`)."""
    args = (np.asarray(v, float) for v in (x, y, heading, length, width))
    return geometry.box_corners(*(torch.from_numpy(a) for a in args)).numpy()


def boxes_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test between oriented rectangles a [4, 2] and b [N, 4, 2] -> [N] bool
    (numpy; :func:`trajhf_rl.geometry.boxes_intersect`).

    Examples:
        >>> a = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
        >>> b = box_corners(np.array([3.0, 5.0]), np.zeros(2), np.zeros(2), 4.0, 2.0)
        >>> boxes_intersect(a, b).tolist()
        [True, False]
    """
    b = np.asarray(b, float).reshape(-1, 4, 2)
    if len(b) == 0:
        return np.zeros(0, bool)
    return geometry.boxes_intersect(torch.from_numpy(np.asarray(a, float))[None], torch.from_numpy(b)).numpy()


# ----------------------------------------------------------------------------- controller


@dataclass
class PlanTracker:
    """Tracks a plan (ego-frame poses at 0.5 s) with pure pursuit and a speed loop.

    Steering follows the kinematic bicycle of highway-env (yaw rate = v sin(beta) / (L/2),
    beta = atan(tan(delta) / 2)); acceleration = ``kp`` * (planned speed - speed), clipped to
    [``acc_min``, ``acc_max``] and rate-limited (``jerk_up`` when rising, ``jerk_down`` when falling).

    Examples:
        >>> tr = PlanTracker()
        >>> plan = np.stack([np.arange(1, 9) * 10.0, np.zeros(8), np.zeros(8)], 1)  # 20 m/s straight
        >>> tr.set_plan(plan, np.zeros(2), 0.0, 0.0)
        >>> a = tr.command(np.zeros(2), 0.0, 15.0, 0.0, 0.1)
        >>> round(a["steering"], 3), a["acceleration"] > 0
        (0.0, True)
    """

    lookahead_s: float = 1.0
    min_lookahead_m: float = 4.0
    kp: float = 1.0
    acc_min: float = -6.0
    acc_max: float = 3.0
    jerk_up: float = 4.0
    jerk_down: float = 10.0
    max_steering: float = 0.4
    steering_rate: float = 0.5  # rad/s
    wheelbase: float = 5.0  # highway-env's vehicle length
    dt_plan: float = 0.5
    _world: np.ndarray | None = field(default=None, repr=False)
    _speeds: np.ndarray | None = field(default=None, repr=False)
    _acc: float = 0.0
    _steer: float = 0.0

    def set_plan(self, plan: np.ndarray, origin: np.ndarray, heading: float, speed: float) -> None:
        """A new plan [L, >=2] in the ego frame at pose (origin, heading), with the speed now."""
        c, s = np.cos(heading), np.sin(heading)
        p = np.asarray(plan, float)[:, :2]
        world = np.stack([origin[0] + c * p[:, 0] - s * p[:, 1], origin[1] + s * p[:, 0] + c * p[:, 1]], 1)
        self._world = np.concatenate([np.asarray(origin, float)[None], world])  # t = 0, 0.5, ..., L * 0.5
        seg = np.linalg.norm(np.diff(self._world, axis=0), axis=1) / self.dt_plan
        self._speeds = np.concatenate([[speed], seg])  # speed at t = 0 and averages over each segment

    def _point(self, t: float) -> np.ndarray:
        ts = np.arange(len(self._world)) * self.dt_plan
        if t >= ts[-1]:  # extrapolate along the last segment
            d = self._world[-1] - self._world[-2]
            return self._world[-1] + d * (t - ts[-1]) / self.dt_plan
        return np.array([np.interp(t, ts, self._world[:, 0]), np.interp(t, ts, self._world[:, 1])])

    def _speed(self, t: float) -> float:
        ts = (np.arange(len(self._speeds)) - 0.5).clip(min=0) * self.dt_plan  # segment means sit mid-segment
        return float(np.interp(t, ts, self._speeds))

    def command(self, pos: np.ndarray, heading: float, speed: float, tau: float, dt: float) -> dict:
        """The action {acceleration, steering} at time ``tau`` since the plan was set."""
        if self._world is None:
            raise RuntimeError("PlanTracker.command before set_plan")
        la = max(self.lookahead_s, self.min_lookahead_m / max(speed, 1e-3))
        target = self._point(tau + la)
        d = target - pos
        ld = max(float(np.hypot(*d)), 1e-3)
        alpha = float(wrap_angle(np.arctan2(d[1], d[0]) - heading))
        kappa = 2.0 * np.sin(alpha) / ld
        beta = np.arcsin(np.clip(kappa * self.wheelbase / 2.0, -1.0, 1.0))
        delta = float(np.clip(np.arctan(2.0 * np.tan(beta)), -self.max_steering, self.max_steering))
        step = self.steering_rate * dt
        self._steer = float(np.clip(delta, self._steer - step, self._steer + step))
        v_target = self._speed(tau + 0.5)
        a = float(np.clip(self.kp * (v_target - speed), self.acc_min, self.acc_max))
        self._acc = float(np.clip(a, self._acc - self.jerk_down * dt, self._acc + self.jerk_up * dt))
        return {"acceleration": self._acc, "steering": self._steer}


# ----------------------------------------------------------------------------- episode log


@dataclass
class EpisodeLog:
    """Per-frame record of one closed-loop episode (F frames at ``dt``; the planner drives from
    ``start_frame``; ``plan_frames`` are the replanning frames).

    Arrays: ``ego`` [F, 5] (x, y, heading, speed, acceleration), ``offroad`` [F] (a corner off every
    lane), ``ttc_violation`` [F] (the constant-velocity projection 0.3/0.6/0.9 s ahead hits an agent
    in front), ``collision`` [F] (at fault), ``collision_any`` [F], ``headway`` [F] s (NaN without
    a leader in the lane within 100 m), ``reference_x`` [F] progress of the reference driver,
    ``lane`` [F] the index of the ego's lane on its road segment (-1 where unknown).
    """

    seed: int
    suite: str
    dt: float
    start_frame: int
    plan_frames: list[int]
    ego: np.ndarray
    offroad: np.ndarray
    ttc_violation: np.ndarray
    collision: np.ndarray
    collision_any: np.ndarray
    headway: np.ndarray
    reference_x: np.ndarray
    plans: list[np.ndarray] = field(default_factory=list)
    lane: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.ego.shape[0])


# ----------------------------------------------------------------------------- the env


def _lane_id(ego) -> int:
    """The index of the ego's lane on its road segment (highway-env's ``lane_index[2]``), -1 if unknown."""
    li = getattr(ego, "lane_index", None)
    return int(li[2]) if li is not None else -1


def lane_changes(lane: np.ndarray, min_frames: int = 5) -> int:
    """Lane changes in a per-frame lane-index track: the changes of lane between the stretches that
    hold one lane for at least ``min_frames`` frames (a box straddling a lane line flickers between
    two indices; a change only counts once the ego stays in the new lane).

    Examples:
        >>> lane_changes(np.array([0] * 10 + [1, 0, 1] + [1] * 10 + [2] * 8))
        2
        >>> lane_changes(np.array([0] * 10 + [1, 0] + [0] * 10))
        0
    """
    lane = np.asarray(lane)
    lane = lane[lane >= 0]
    if len(lane) == 0:
        return 0
    cuts = np.flatnonzero(np.diff(lane)) + 1
    starts, ends = np.r_[0, cuts], np.r_[cuts, len(lane)]
    held = [lane[a] for a, b in zip(starts, ends, strict=True) if b - a >= min_frames]
    return int(sum(1 for a, b in zip(held, held[1:], strict=False) if a != b))


def road_end_x(road) -> float:
    """The largest x of any lane's end on the road: where a road that ends (merge-v0's main road ends at
    x = 460 m) stops being drivable; highway-v0's lanes run 10 km."""
    return float(max(lane.position(lane.length, 0.0)[0] for lane in road.network.lanes_list()))


def end_in_view(front_x: float, road_end: float, suite: ScenarioSuite) -> bool:
    """Whether an episode ends here: the road's end (:func:`road_end_x`) is within the suite's
    ``end_in_view_m`` ahead of the ego's front (no setting: the front has reached it).

    Examples:
        >>> merge = ScenarioSuite(name="m", env_id="merge-v0", end_in_view_m=90.0)
        >>> end_in_view(369.0, 460.0, merge), end_in_view(371.0, 460.0, merge)
        (False, True)
    """
    return front_x + float(suite.end_in_view_m or 0.0) >= road_end


def leader_gap(road, ego, max_gap: float = 100.0):
    """(bumper gap in metres, the leader) of the car ahead in the ego's lane; (NaN, None) without one
    within ``max_gap``."""
    try:
        front, _ = road.neighbour_vehicles(ego, ego.lane_index)
    except (KeyError, ValueError):
        return float("nan"), None
    if front is None:
        return float("nan"), None
    lane = road.network.get_lane(ego.lane_index)
    gap = lane.local_coordinates(front.position)[0] - lane.local_coordinates(ego.position)[0]
    gap -= (front.LENGTH + ego.LENGTH) / 2
    return (float(gap), front) if gap <= max_gap else (float("nan"), None)


def _leader_headway(road, ego, max_gap: float = 100.0) -> float:
    gap, front = leader_gap(road, ego, max_gap)
    return float("nan") if front is None else float(max(gap, 0.0) / max(ego.speed, 0.1))


def _offroad(road, ego) -> bool:
    corners = box_corners(ego.position[0], ego.position[1], ego.heading, ego.LENGTH, ego.WIDTH)
    lanes = road.network.lanes_list()
    return not all(any(lane.on_lane(c, margin=0.0) for lane in lanes) for c in corners)


def _ttc_violation(road, ego) -> bool:
    """:func:`trajhf_rl.geometry.ttc_violation` on the road's vehicles at their current velocity."""
    others = [v for v in road.vehicles if v is not ego]
    if not others:
        return False
    t = lambda a: torch.as_tensor(np.asarray(a, float))  # noqa: E731
    hd = np.array([v.heading for v in others])
    sp = np.array([v.speed for v in others])
    return bool(
        geometry.ttc_violation(
            t(ego.position),
            t(ego.heading),
            t(ego.speed * np.array([np.cos(ego.heading), np.sin(ego.heading)])),
            t([ego.LENGTH, ego.WIDTH]),
            t([v.position for v in others]),
            t(hd),
            t(np.stack([sp * np.cos(hd), sp * np.sin(hd)], -1)),
            t([(v.LENGTH, v.WIDTH) for v in others]),
            torch.ones(len(others), dtype=torch.bool),
        )
    )


def _at_fault(road, ego) -> bool:
    """A collision counts against the ego unless it was hit from behind in its own lane
    (:func:`trajhf_rl.geometry.rear_ended`)."""
    pose = torch.tensor([*ego.position, ego.heading], dtype=torch.float64)
    for v in road.vehicles:
        if v is ego or not v.crashed:
            continue
        if np.hypot(*(v.position - ego.position)) > 2 * ego.LENGTH:
            continue
        if not geometry.rear_ended(pose, ego.LENGTH, ego.WIDTH, torch.as_tensor(np.asarray(v.position, float))):
            return True
    return False


class ClosedLoopEpisode:
    """One highway-env episode whose ego follows a planner's plans (not a gymnasium env: its observation
    is a scene TensorDict and its action a whole plan): ``reset(seed)`` -> scene, ``step(plan)`` -> scene.

    Args:
        schema: the planner's scene schema (``planner.schema``).
        suite: scenario suite name or :class:`ScenarioSuite` (``envs/suites``).
        replan_hz: replanning frequency (1 or 2 Hz; the plan is tracked in between).
        duration_s: planner-driven seconds per episode (after the warm-up).
        warmup_profile: the IDM/MOBIL profile that drives the warm-up and the reference.

    Examples:
        >>> env = ClosedLoopEpisode(SceneSchema(), "highway", duration_s=1.0)  # doctest: +SKIP
        >>> scene = env.reset(seed=0)  # a [1] scene TensorDict  # doctest: +SKIP
        >>> while not env.done:  # doctest: +SKIP
        ...     scene = env.step(planner.plan(scene, 8)["plan"][0].numpy())
        >>> log = env.log()  # per-frame EpisodeLog for trajhf_rl.evaluation.pdms  # doctest: +SKIP
    """

    def __init__(
        self,
        schema: SceneSchema,
        suite: str | ScenarioSuite = "highway",
        *,
        replan_hz: float = 2.0,
        duration_s: float = 20.0,
        warmup_profile: str = "normal",
        tracker: PlanTracker | None = None,
    ):
        self.schema = schema
        self.suite = suite if isinstance(suite, ScenarioSuite) else ScenarioSuite.load(suite)
        self.freq = int(self.suite.simulation_frequency)
        self.dt = 1.0 / self.freq
        if not 0 < replan_hz <= self.freq or (self.freq / replan_hz) % 1:
            raise ValueError(f"replan_hz={replan_hz} must divide the simulation frequency {self.freq} Hz")
        self.replan_every = int(round(self.freq / replan_hz))
        self.duration_frames = int(round(duration_s * self.freq))
        self.profile = StyleProfile.load(warmup_profile)
        self.tracker_template = tracker or PlanTracker()
        self.stride = int(round(schema.dt / self.dt))
        self._window = schema.history * self.stride + 1
        self.done = True

    # -- simulation helpers
    def _prune(self) -> None:
        prune_vehicles(self.road, self.ego, self.suite.prune)

    def _record(self) -> None:
        f = self.frame
        for v in self.road.vehicles:
            k = id(v)
            if k not in self._tracks:
                self._tracks[k] = {"size": (float(v.LENGTH), float(v.WIDTH)), "rows": {}}
            acc = float(v.action.get("acceleration", 0.0)) if isinstance(v.action, dict) else 0.0
            self._tracks[k]["rows"][f] = (v.position[0], v.position[1], v.heading, v.speed, acc)
        old = f - self._window
        for k in list(self._tracks):
            self._tracks[k]["rows"].pop(old, None)
            if not self._tracks[k]["rows"]:
                del self._tracks[k]
        e = self.ego
        self._log["ego"].append(
            (e.position[0], e.position[1], e.heading, e.speed, float(e.action.get("acceleration", 0.0)))
        )
        self._log["offroad"].append(_offroad(self.road, e))
        self._log["ttc"].append(_ttc_violation(self.road, e))
        self._log["collision_any"].append(bool(e.crashed))
        self._log["collision"].append(bool(e.crashed) and _at_fault(self.road, e))
        self._log["headway"].append(_leader_headway(self.road, e))
        self._log["lane"].append(_lane_id(e))

    def _advance(self) -> None:
        self.road.act()
        self.road.step(self.dt)
        self.frame += 1
        if self.frame % self.freq == 0:
            self._prune()
        self._record()

    def _scene(self) -> TensorDict:
        f0 = self.frame
        lo = f0 - self._window + 1
        nf = self._window + self.schema.future * self.stride  # the future is padding (invalid)
        keys = [id(self.ego)] + [k for k in self._tracks if k != id(self.ego)]
        a = len(keys)
        xy, hd, sp, acc = np.zeros((a, nf, 2)), np.zeros((a, nf)), np.zeros((a, nf)), np.zeros((a, nf))
        valid, size = np.zeros((a, nf), bool), np.zeros((a, 2))
        for i, k in enumerate(keys):
            tr = self._tracks[k]
            size[i] = tr["size"]
            for f, row in tr["rows"].items():
                j = f - lo
                if 0 <= j < self._window:
                    xy[i, j], hd[i, j], sp[i, j], acc[i, j] = row[:2], row[2], row[3], row[4]
                    valid[i, j] = True
        last = self._window - 1
        xy[0, last + 1 :] = xy[0, last]  # the ego's "future" is never read by the planner
        hd[0, last + 1 :] = hd[0, last]
        valid[0, last + 1 :] = True
        ex = self.ego.position[0]
        rec = Recording(
            name=f"closed-loop-{self.seed}",
            dt=self.dt,
            xy=xy,
            heading=hd,
            speed=sp,
            acc=acc,
            valid=valid,
            size=size,
            lanes=lane_geometry(self.road, ex - 150.0, ex + 250.0),
        )
        s = extract_scene(rec, 0, last, self.schema)
        s[SCENE.style] = np.int64(-1)
        s[SCENE.source] = np.int64(0)
        s[SCENE.recording_id] = np.int64(self.seed)
        s[SCENE.time] = np.float32(self.frame * self.dt)
        return stack_scenes([s], self.schema)

    # -- public API
    def reset(self, seed: int) -> TensorDict:
        """Start the seeded episode, drive the warm-up with the profile, return the first scene [1]."""
        self.seed = int(seed)
        self.env = make_env(self.suite, self.seed)
        self.road, self.ego = install_ego(self.env, self.profile)
        self.frame, self._tracks = 0, {}
        self._log = {k: [] for k in ("ego", "offroad", "ttc", "collision", "collision_any", "headway", "lane")}
        self._prune()
        self._record()
        warm = int(round(self.suite.warmup_s * self.freq))
        while self.frame < warm:
            self._advance()
        self.start_frame = self.frame
        self.road_end = road_end_x(self.road)
        from highway_env.vehicle.kinematics import Vehicle

        acc0 = float(self.ego.action.get("acceleration", 0.0)) if isinstance(self.ego.action, dict) else 0.0
        self.ego.__class__ = Vehicle  # from now on the ego executes the tracker's actions only
        self.ego.action = {"acceleration": acc0, "steering": 0.0}
        self.tracker = dataclasses.replace(self.tracker_template)  # a fresh tracker state per episode
        self.tracker._acc = acc0  # the jerk limit starts from the warm-up driver's acceleration
        self.plan_frames: list[int] = []
        self.plans: list[np.ndarray] = []
        self.done = bool(self.ego.crashed)
        return self._scene()

    def step(self, plan) -> TensorDict | None:
        """Track ``plan`` ([L, >=2] ego-frame poses at 0.5 s, metres) until the next replan.

        Returns the next scene [1], or None when the episode ended (time up, a collision, or the end of a
        road that ends came into view: :func:`end_in_view`).
        """
        if self.done:
            raise RuntimeError("step() on a finished episode; call reset(seed)")
        plan = np.asarray(plan.detach().cpu() if isinstance(plan, torch.Tensor) else plan, float)
        if plan.ndim != 2 or plan.shape[0] != self.schema.future or plan.shape[1] < 2:
            raise ValueError(f"plan must be [{self.schema.future}, >=2] ego-frame poses, got shape {plan.shape}")
        e = self.ego
        self.tracker.set_plan(plan, e.position.copy(), float(e.heading), float(e.speed))
        self.plan_frames.append(self.frame)
        self.plans.append(plan)
        for i in range(self.replan_every):
            e.action = self.tracker.command(e.position, float(e.heading), float(e.speed), i * self.dt, self.dt)
            self._advance()
            at_end = end_in_view(e.position[0] + 0.5 * e.LENGTH, self.road_end, self.suite)  # merge: the road ends
            if e.crashed or at_end or self.frame - self.start_frame >= self.duration_frames:
                self.done = True
                break
        if self.done:
            self.env.close()
            return None
        return self._scene()

    def log(self) -> EpisodeLog:
        """The per-frame log of the episode so far, with the reference driver's progress."""
        ego = np.asarray(self._log["ego"], float)
        ref = reference_rollout(self.suite, self.seed, self.profile, len(ego))
        return EpisodeLog(
            seed=self.seed,
            suite=self.suite.name,
            dt=self.dt,
            start_frame=self.start_frame,
            plan_frames=list(self.plan_frames),
            ego=ego,
            offroad=np.asarray(self._log["offroad"], bool),
            ttc_violation=np.asarray(self._log["ttc"], bool),
            collision=np.asarray(self._log["collision"], bool),
            collision_any=np.asarray(self._log["collision_any"], bool),
            headway=np.asarray(self._log["headway"], float),
            reference_x=ref,
            plans=list(self.plans),
            lane=np.asarray(self._log["lane"], np.int64),
        )


def reference_rollout(suite: ScenarioSuite, seed: int, profile: StyleProfile, frames: int) -> np.ndarray:
    """Longitudinal position [frames] of the reference driver: ``profile`` drives the seeded episode.

    After a crash the position is held (the reference makes no more progress).
    """
    return profile_rollout(suite, seed, profile, frames, record=("x",))["x"]


def profile_rollout(
    suite: ScenarioSuite,
    seed: int,
    profile: StyleProfile,
    frames: int,
    *,
    warmup: StyleProfile | None = None,
    switch_frame: int = 0,
    record: tuple[str, ...] = ("x", "speed", "headway", "lane", "offroad"),
    stop_at_end: bool = False,
) -> dict[str, np.ndarray]:
    """An IDM/MOBIL profile driving the seeded episode: per frame ``x``, ``speed``, ``headway``,
    ``lane`` [frames] (the lane index on the road segment, as :class:`EpisodeLog`'s) and ``offroad``
    (the closed-loop DAC check on this driver, which follows lanes: any True is a false alarm of the
    check on the suite's road). ``record`` picks what is computed (the reference rollout of every
    episode's EP only needs ``x``; the headway and lane checks cost a neighbour search per frame).

    With ``warmup``, that profile drives the first ``switch_frame`` frames and ``profile`` takes
    over from there (the closed-loop episode's warm-up, then the style's driver in the planner's
    place): the closed-loop style oracle compares a planner with it on the same traffic. After a
    crash the ego is held (position, speed 0, headway NaN). ``stop_at_end``: the run ends, as a
    planner's episode does, at the first frame where the road's end is in view (:func:`end_in_view`);
    the arrays are that long.

    Examples:
        >>> suite = ScenarioSuite.load("highway")  # doctest: +SKIP
        >>> normal = StyleProfile.load("normal")  # doctest: +SKIP
        >>> aggressive = StyleProfile.load("aggressive")  # doctest: +SKIP
        >>> r = profile_rollout(suite, 0, aggressive, 230, warmup=normal, switch_frame=30)  # doctest: +SKIP
        >>> r["speed"][30:].mean() > profile_rollout(suite, 0, normal, 230)["speed"][30:].mean()  # doctest: +SKIP
        True
    """
    env = make_env(suite, seed)
    road, ego = install_ego(env, warmup if warmup is not None and switch_frame > 0 else profile)
    dt, freq = 1.0 / suite.simulation_frequency, int(suite.simulation_frequency)
    prune_vehicles(road, ego, suite.prune)  # the same pruning as the planner's episode: identical warm-ups
    unknown = set(record) - {"x", "speed", "headway", "lane", "offroad"}
    if unknown:
        raise ValueError(f"profile_rollout: unknown record keys {sorted(unknown)}")
    out = {k: np.full(frames, np.nan) for k in ("x", "speed", "headway") if k in record or k == "x"}
    if "lane" in record:
        out["lane"] = np.full(frames, -1, np.int64)
    if "offroad" in record:
        out["offroad"] = np.zeros(frames, bool)
    fork = warmup is not None and switch_frame > 0
    end = road_end_x(road) if stop_at_end else math.inf
    for f in range(frames):
        if f > 0 and not ego.crashed:
            road.act()
            road.step(dt)
            if f % freq == 0:
                prune_vehicles(road, ego, suite.prune)
        out["x"][f] = ego.position[0]
        if "speed" in out:
            out["speed"][f] = 0.0 if ego.crashed else ego.speed
        if "lane" in out:
            out["lane"][f] = _lane_id(ego)
        if "offroad" in out:
            out["offroad"][f] = _offroad(road, ego)  # the DAC check on a driver that never leaves the road
        if "headway" in out and not ego.crashed:
            out["headway"][f] = _leader_headway(road, ego)
        if fork and f == switch_frame:  # from this frame's action on (the planner's first): the profile drives,
            ego.__class__ = profile.vehicle_class()  # the same fork as the switch episodes' styled futures
            ego.target_speed = profile.target_speed
        if f > switch_frame and end_in_view(ego.position[0] + 0.5 * ego.LENGTH, end, suite):
            out = {k: v[: f + 1] for k, v in out.items()}  # the planner's episode would end here too
            break
    env.close()
    return out


def drive_episode(
    planner,
    env: ClosedLoopEpisode,
    seed: int,
    *,
    k: int = 8,
    generator: torch.Generator | None = None,
    scenes: list | None = None,
    on_plan: Callable[[TensorDict, TensorDict], None] | None = None,
) -> EpisodeLog:
    """One closed-loop episode with ``planner`` (its EM-aggregated plan of K samples) in the loop.

    With ``scenes`` (a list), every scene the planner was asked to plan from is appended to it (the
    closed-loop states, e.g. as RL scenes: :func:`trajhf_rl.evaluation.closed_loop_eval.closed_loop_states`).
    ``on_plan(scene, out)`` is called at every replan with the planner's output, before the plan is
    driven, while ``env`` still holds that replan's traffic (e.g.
    :func:`trajhf_rl.evaluation.anatomy.collision_anatomy` records what the safety checks saw)."""
    dev = next(planner.parameters()).device
    g = generator or torch.Generator(device=dev).manual_seed(seed)
    scene = env.reset(seed)
    planner.eval()
    while scene is not None:
        if scenes is not None:
            scenes.append(scene)
        with torch.no_grad():
            out = planner.plan(scene.to(dev), k, generator=g)
        if on_plan is not None:
            on_plan(scene, out)
        scene = env.step(out.get("plan")[0].float().cpu().numpy())
    return env.log()
