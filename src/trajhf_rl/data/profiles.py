"""Driving-style profiles and scenario suites, read from YAML files in ``envs/``.

A name is resolved as a path to a YAML file if one exists, else as ``<name>.yaml`` in the folders of
``$TRAJHF_STYLE_PATH`` (``$TRAJHF_SUITE_PATH`` for suites), else in ``<envs>/styles/`` (or ``suites/``),
where ``<envs>`` is ``$TRAJHF_ENVS_DIR``, else the checkout's top-level ``envs/``, else the copy
installed with the package (``trajhf_rl/_envs``, shipped in the wheel).

A style file holds the IDM/MOBIL profile (``idm:``, ``mobil:``) and, optionally, the settings measured
for it (``finetune:``, ``reward_model:``), its own preference-mining rules (``mining:``) and the
statistics its oracle compares (``oracle:``); see :func:`style_rules`.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import yaml

_REPO_ENVS = Path(__file__).resolve().parents[3] / "envs"
_INSTALLED_ENVS = Path(__file__).resolve().parents[1] / "_envs"


class ProfileError(ValueError):
    """A style profile or suite file is missing or malformed."""


def envs_dir() -> Path:
    """The folder holding ``styles/`` and ``suites/``."""
    if "TRAJHF_ENVS_DIR" in os.environ:
        return Path(os.environ["TRAJHF_ENVS_DIR"])
    return _REPO_ENVS if (_REPO_ENVS / "styles").is_dir() else _INSTALLED_ENVS


def search_dirs(kind: str) -> list[Path]:
    """Where ``styles`` or ``suites`` are looked up, first match wins: the folders of
    ``$TRAJHF_STYLE_PATH`` / ``$TRAJHF_SUITE_PATH`` (``os.pathsep``-separated, your own files, found
    by every process the pipeline starts), then ``<envs>/<kind>``."""
    var = {"styles": "TRAJHF_STYLE_PATH", "suites": "TRAJHF_SUITE_PATH"}.get(kind, "")
    extra = [Path(d) for d in os.environ.get(var, "").split(os.pathsep) if d]
    return [*extra, envs_dir() / kind]


def available(kind: str) -> list[str]:
    """Names of the available ``styles`` or ``suites``."""
    return sorted({p.stem for d in search_dirs(kind) if d.is_dir() for p in d.glob("*.yaml")})


def _resolve(name: str, kind: str) -> Path:
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p
    dirs = search_dirs(kind)
    for d in dirs:
        cand = d / f"{name}.yaml"
        if cand.is_file():
            return cand
    raise ProfileError(
        f"unknown {kind[:-1]} '{name}': no file {name}.yaml in {', '.join(str(d) for d in dirs)} "
        f"(available: {', '.join(available(kind)) or 'none'})"
    )


def _load_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ProfileError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: expected a mapping at the top level")
    return data


STYLE_SECTIONS = ("finetune", "reward_model")  # the stage settings a style file may carry


def style_settings(name: str, section: str = "finetune") -> dict:
    """A style file's optional ``finetune:`` or ``reward_model:`` section: the settings measured for
    that style (keys of the pipeline's section of that name, e.g. ``alpha: 0.5``), applied under the
    user's overrides by the pipeline and the experiment script. Empty when the file has none (a user
    style).

    Examples:
        >>> style_settings("aggressive", "finetune")["alpha"] > 0
        True
    """
    if section not in STYLE_SECTIONS:
        raise ValueError(f"section must be one of {', '.join(STYLE_SECTIONS)}, got {section!r}")
    path = _resolve(name, "styles")
    sec = _load_yaml(path).get(section) or {}
    if not isinstance(sec, dict):
        raise ProfileError(f"{path}: field '{section}' must be a mapping of {section} keys, got {sec!r}")
    for k, v in sec.items():
        if isinstance(v, dict | list):
            raise ProfileError(f"{path}: {section}.{k} must be a single value, got {v!r}")
    return dict(sec)


STYLE_FILE_FIELDS = {"name", "description", "idm", "mobil", "finetune", "reward_model", "mining", "oracle"}
STATISTICS = ("speed", "acc", "acc_abs", "jerk", "headway", "lane_change")  # of data.style_stats.style_statistics
DIRECTIONS = ("higher", "lower")


@dataclass(frozen=True)
class MiningRule:
    """One preference-mining rule of a style: the style's future has a ``higher`` or ``lower``
    ``statistic`` (a key of :func:`~trajhf_rl.data.style_stats.style_statistics`) than normal driving.

    On generated highway scenes, "than normal" is the normal counterfactual of the same scene, by at
    least ``min_diff`` (the statistic's units); on recorded driving, the statistic beyond the
    quartile of the recordings (above P75 for ``higher``, below P25 for ``lower``).

    Examples:
        >>> MiningRule("jerk", "lower", 0.2).signed(3.0)
        -3.0
    """

    statistic: str
    direction: str
    min_diff: float = 0.0

    def signed(self, value):
        """The statistic (or a difference of it) turned so that larger means more of the style."""
        return value if self.direction == "higher" else -value


@dataclass(frozen=True)
class StyleRules:
    """What makes a style a style, beyond its IDM/MOBIL profile: the rules that mine its preference
    scenes and the statistics its oracle compares. ``mining`` ``None``: the built-in rules (lane
    change, speed and headway in the direction of the profile's desired speed against normal);
    ``oracle`` ``None``: mean speed (scale 2 m/s) and time headway (scale 0.5 s).

    Examples:
        >>> style_rules("aggressive").mining is None
        True
    """

    mining: tuple[MiningRule, ...] | None = None
    oracle: dict[str, float] | None = None


def style_rules(name: str) -> StyleRules:
    """A style file's optional ``mining:`` (a list of ``{statistic, direction, min_diff}``) and
    ``oracle:`` (``{statistic: scale}``) sections, checked; errors name the file and the field.

    Examples:
        >>> style_rules("defensive").oracle is None
        True
    """
    path = _resolve(name, "styles")
    data = _load_yaml(path)
    mining, oracle = data.get("mining"), data.get("oracle")
    rules = None
    if mining is not None:
        if not isinstance(mining, list) or not mining:
            raise ProfileError(f"{path}: field 'mining' must be a non-empty list of {{statistic, direction, min_diff}}")
        rules = []
        for i, r in enumerate(mining):
            where = f"{path}: mining[{i}]"
            if not isinstance(r, dict):
                raise ProfileError(f"{where} must be a mapping {{statistic, direction, min_diff}}, got {r!r}")
            unknown = set(r) - {"statistic", "direction", "min_diff"}
            if unknown:
                raise ProfileError(f"{where}: unknown fields {sorted(unknown)}")
            stat, direction = r.get("statistic"), r.get("direction")
            if stat not in STATISTICS:
                raise ProfileError(f"{where}.statistic must be one of {', '.join(STATISTICS)}, got {stat!r}")
            if direction not in DIRECTIONS:
                raise ProfileError(f"{where}.direction must be 'higher' or 'lower', got {direction!r}")
            try:
                diff = float(r.get("min_diff", 0.0))
            except (TypeError, ValueError) as e:
                raise ProfileError(f"{where}.min_diff must be a number, got {r.get('min_diff')!r}") from e
            if not diff >= 0.0:
                raise ProfileError(f"{where}.min_diff must be >= 0, got {diff}")
            rules.append(MiningRule(stat, direction, diff))
        rules = tuple(rules)
    scales = None
    if oracle is not None:
        if not isinstance(oracle, dict) or not oracle:
            raise ProfileError(f"{path}: field 'oracle' must be a non-empty mapping {{statistic: scale}}")
        scales = {}
        for stat, scale in oracle.items():
            if stat not in STATISTICS:
                raise ProfileError(f"{path}: oracle.{stat}: not a statistic (one of {', '.join(STATISTICS)})")
            if isinstance(scale, bool) or not isinstance(scale, int | float) or not scale > 0:
                raise ProfileError(f"{path}: oracle.{stat} must be a positive scale, got {scale!r}")
            scales[str(stat)] = float(scale)
    return StyleRules(rules, scales)


@dataclass(frozen=True)
class StyleProfile:
    """IDM/MOBIL parameters that define a driving style.

    Examples:
        >>> p = StyleProfile.load("aggressive")
        >>> p.target_speed > StyleProfile.load("defensive").target_speed
        True
    """

    name: str
    target_speed: float
    time_wanted: float
    distance_wanted: float
    acc_max: float
    comfort_acc_max: float
    comfort_acc_min: float
    delta: float
    politeness: float
    lane_change_min_acc_gain: float
    lane_change_max_braking_imposed: float
    lane_change_delay: float
    description: str = ""

    _RANGES = {
        "target_speed": (1.0, 60.0),
        "time_wanted": (0.1, 10.0),
        "distance_wanted": (1.0, 50.0),
        "acc_max": (0.1, 15.0),
        "comfort_acc_max": (0.1, 15.0),
        "comfort_acc_min": (-15.0, -0.1),
        "delta": (1.0, 10.0),
        "politeness": (0.0, 1.0),
        "lane_change_min_acc_gain": (0.0, 10.0),
        "lane_change_max_braking_imposed": (0.0, 15.0),
        "lane_change_delay": (0.1, 20.0),
    }

    @classmethod
    def load(cls, name: str) -> StyleProfile:
        """Load a profile by name or path; errors name the file and field."""
        path = _resolve(name, "styles")
        data = _load_yaml(path)
        top = set(data) - STYLE_FILE_FIELDS
        if top:
            known = ", ".join(sorted(STYLE_FILE_FIELDS))
            raise ProfileError(f"{path}: unknown fields {sorted(top)} (a style file has {known})")
        flat: dict = {"name": str(data.get("name", path.stem)), "description": str(data.get("description", ""))}
        for section in ("idm", "mobil"):
            sec = data.get(section)
            if not isinstance(sec, dict):
                raise ProfileError(f"{path}: missing section '{section}'")
            flat.update(sec)
        for fname, (lo, hi) in cls._RANGES.items():
            if fname not in flat:
                raise ProfileError(f"{path}: missing field '{fname}'")
            try:
                v = float(flat[fname])
            except (TypeError, ValueError) as e:
                raise ProfileError(f"{path}: field '{fname}' must be a number, got {flat[fname]!r}") from e
            if not lo <= v <= hi:
                raise ProfileError(f"{path}: field '{fname}' = {v} outside [{lo}, {hi}]")
            flat[fname] = v
        unknown = set(flat) - set(cls._RANGES) - {"name", "description"}
        if unknown:
            raise ProfileError(f"{path}: unknown fields {sorted(unknown)}")
        return cls(**flat)

    def to_dict(self) -> dict:
        return asdict(self)

    def vehicle_class(self):
        """An ``IDMVehicle`` subclass with this profile's parameters (highway-env)."""
        from highway_env.vehicle.behavior import IDMVehicle

        attrs = {
            "ACC_MAX": self.acc_max,
            "COMFORT_ACC_MAX": self.comfort_acc_max,
            "COMFORT_ACC_MIN": self.comfort_acc_min,
            "DISTANCE_WANTED": self.distance_wanted,
            "TIME_WANTED": self.time_wanted,
            "DELTA": self.delta,
            "POLITENESS": self.politeness,
            "LANE_CHANGE_MIN_ACC_GAIN": self.lane_change_min_acc_gain,
            "LANE_CHANGE_MAX_BRAKING_IMPOSED": self.lane_change_max_braking_imposed,
            "LANE_CHANGE_DELAY": self.lane_change_delay,
        }
        return type(f"{self.name.title().replace('-', '')}StyleVehicle", (IDMVehicle,), attrs)


@dataclass(frozen=True)
class ScenarioSuite:
    """A highway-env scenario and how scenes are cut from its episodes.

    Examples:
        >>> ScenarioSuite.load("highway").env_id
        'highway-v0'
    """

    name: str
    env_id: str
    config: dict = field(default_factory=dict)
    simulation_frequency: int = 10
    warmup_s: float = 4.0
    scene_stride_s: float = 4.0
    scenes_per_episode: int = 3
    prune: dict | None = None
    end_in_view_m: float | None = None

    @classmethod
    def load(cls, name: str) -> ScenarioSuite:
        path = _resolve(name, "suites")
        data = _load_yaml(path)
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ProfileError(f"{path}: unknown fields {sorted(unknown)}")
        if "env_id" not in data:
            raise ProfileError(f"{path}: missing field 'env_id'")
        data.setdefault("name", path.stem)
        suite = cls(**data)
        if suite.warmup_s < 2.0:
            raise ProfileError(f"{path}: field 'warmup_s' = {suite.warmup_s}, expected >= 2.0 (2 s of history)")
        if suite.scenes_per_episode < 1:
            raise ProfileError(f"{path}: field 'scenes_per_episode' must be >= 1")
        if int(suite.simulation_frequency) % 2:
            raise ProfileError(f"{path}: field 'simulation_frequency' must be even (scenes are at 2 Hz)")
        if suite.end_in_view_m is not None and not (
            isinstance(suite.end_in_view_m, (int, float)) and 0 <= suite.end_in_view_m < 1e4
        ):
            raise ProfileError(f"{path}: field 'end_in_view_m' = {suite.end_in_view_m!r}, expected metres in [0, 1e4)")
        return suite

    def to_dict(self) -> dict:
        return asdict(self)
