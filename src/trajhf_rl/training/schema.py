"""Typed configs of the entry points: one dataclass per entry point, one nested dataclass per section.

Each objective's settings live in its own section (``grpo``, ``ppo``, ``dpo``; ``sl`` is trained by the
``offline`` loop and has no settings of its own), the optimiser in ``train``, the collector loop in
``online``. The dataclasses hold the *types*; every setting's one default is in the entry point's YAML
file (``trajhf_rl/configs/*.yaml``, commented there), so a field has no Python default that could
disagree with it. A config loads as: the YAML defaults, then the caller's settings (a ``key=value``
list or a mapping), then :func:`check_config` against the dataclass: an unknown key, a missing key or
a value of the wrong type (a string for an integer, a word outside a closed set) is a
:class:`~trajhf_rl.training.config.ConfigError` naming the dotted key and the type expected.

Examples:
    >>> cfg = FinetuneConfig.load(["online.iterations=5", "grpo.alpha=0.3"])
    >>> cfg.online.iterations, cfg.grpo.alpha, cfg.ppo.clip_epsilon
    (5, 0.3, 0.2)
    >>> FinetuneConfig.load({"online": {"iterations": 5}}).to_dict()["online"]["iterations"]
    5
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Union

from trajhf_rl.training.config import ConfigError

Amp = Literal["none", "bf16"]
Logger = Literal["csv", "tensorboard", "wandb", "mlflow", "trackio"]
Threads = Union[int, Literal["auto"]]  # noqa: UP007  (a Literal in a | union reads badly in the errors)


# -- bounds: a field's allowed values beyond its type (checked by check_config, named in its errors)


def _bound(says: str, ok):
    """A factory of fields (one new ``dataclasses.field`` per use) with this bound."""
    return lambda: dataclasses.field(metadata={"says": says, "ok": ok})


def _finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


GE0 = _bound(">= 0", lambda x: _finite(x) and x >= 0)
GE1 = _bound(">= 1", lambda x: _finite(x) and x >= 1)
GT0 = _bound("> 0 (finite)", lambda x: _finite(x) and x > 0)
UNIT = _bound("in [0, 1]", lambda x: _finite(x) and 0 <= x <= 1)
FRAC = _bound("in (0, 1]", lambda x: _finite(x) and 0 < x <= 1)
BETA = _bound("in [0, 1)", lambda x: _finite(x) and 0 <= x < 1)
LR = _bound("in (0, 10]", lambda x: _finite(x) and 0 < x <= 10)
T = _bound("in 1..1000 (denoising steps)", lambda x: _finite(x) and 1 <= x <= 1000)
DEVICE = _bound("cpu, cuda, cuda:N or auto", lambda x: bool(re.fullmatch(r"cpu|auto|cuda(:\d{1,3})?", str(x))))
PATH = _bound("a path", lambda x: bool(str(x)) and "\0" not in str(x))
OUT = _bound(
    "a folder path (not an existing file)",
    lambda x: bool(str(x)) and "\0" not in str(x) and not (Path(str(x)).exists() and not Path(str(x)).is_dir()),
)


class _Typed:
    """What every config dataclass can do: load (YAML defaults + caller settings, checked) and dump."""

    CONFIG: typing.ClassVar[str] = ""

    @classmethod
    def load(cls, cfg: Mapping | Sequence[str] | None = None):
        """The entry point's YAML defaults with ``cfg`` on top (``key=value`` list or mapping), typed."""
        from trajhf_rl.training.config import resolve_config
        from trajhf_rl.training.entrypoints import config_path

        return cls.from_dict(resolve_config(config_path(cls.CONFIG), cfg, schema=cls))

    @classmethod
    def check_dict(cls, data: Mapping) -> dict:
        """A complete config mapping checked against this dataclass (:func:`check_config`), as a dict."""
        return check_config(cls, dict(data))

    @classmethod
    def from_dict(cls, data: Mapping):
        """A complete config mapping (every key, as the YAML file has them) as this dataclass."""
        return _build(cls, check_config(cls, dict(data)))

    def to_dict(self) -> dict:
        """The config as the nested dict the entry points read."""
        return dataclasses.asdict(self)


# -- pretrain ---------------------------------------------------------------------------------------


@dataclass
class PretrainModel:
    head: Literal["diffusion", "regression"]
    dim: int = GE1()
    depth: int = GE1()
    heads: int = GE1()
    T: int = T()
    schedule: Literal["cosine", "linear"]
    variance: Literal["posterior", "beta"]
    clip_x0: float = GT0()
    bev_channels: list[int] = GE1()
    use_bev: bool
    use_agents: bool
    use_lanes: bool
    compile: bool


@dataclass
class PretrainTrain:
    steps: int = GE0()
    batch_size: int = GE1()
    lr: float = LR()
    weight_decay: float = GE0()
    grad_clip: float = GT0()
    num_threads: Threads = GE1()
    device: str = DEVICE()
    amp: Amp


@dataclass
class EvalEvery:
    every: int = GE1()
    k: int = GE1()
    max_scenes: int = GE1()


@dataclass
class CheckpointEvery:
    every: int = GE1()


@dataclass
class Distributed:
    backend: str | None
    timeout_s: float = GT0()


@dataclass
class PretrainConfig(_Typed):
    """``trajhf_rl.training.pretrain.pretrain``'s config (defaults: ``configs/pretrain.yaml``).

    Examples:
        >>> PretrainConfig.load(["train.steps=10"]).train.steps
        10
    """

    CONFIG: typing.ClassVar[str] = "pretrain"
    data: str = PATH()
    out: str = OUT()
    seed: int
    model: PretrainModel
    train: PretrainTrain
    eval: EvalEvery
    checkpoint: CheckpointEvery
    logger: Logger
    progress: bool
    distributed: Distributed
    force_resume: bool


# -- reward model -----------------------------------------------------------------------------------


@dataclass
class Autoencoder:
    enabled: bool
    epochs: int = GE0()
    lr: float = LR()
    batch_size: int = GE1()
    delta: float = GE0()
    smooth_weight: float = GE0()


@dataclass
class RewardModelSection:
    dim: int = GE1()
    heads: int = GE1()
    hidden: int = GE1()
    style_features: bool
    margin: float = GE0()
    lr: float = LR()
    batch_size: int = GE1()
    epochs: int = GE0()
    patience: int = GE1()
    freeze_encoder: bool
    weight_decay: float = GE0()
    mirror: bool
    hard_negatives: bool
    raw_negatives: bool


@dataclass
class TrainRewardModelConfig(_Typed):
    """``trajhf_rl.training.reward_model.train_reward_model``'s config (``configs/reward_model.yaml``).

    Examples:
        >>> TrainRewardModelConfig.load({"reward_model": {"epochs": 3}}).reward_model.epochs
        3
    """

    CONFIG: typing.ClassVar[str] = "reward_model"
    planner: str
    dp: str
    out: str = OUT()
    seed: int
    q: int = GE1()
    data_fraction: float = FRAC()
    autoencoder: Autoencoder
    reward_model: RewardModelSection
    device: str = DEVICE()
    amp: Amp
    cv_folds: int = GE0()
    logger: Logger
    threads: Threads = GE1()
    progress: bool


# -- finetune ---------------------------------------------------------------------------------------


@dataclass
class SafetyWeights:
    collision: float = GE0()
    drivable_area: float = GE0()
    ttc: float = GE0()
    comfort: float = GE0()
    safe_distance: float = GE0()


@dataclass
class Optimiser:
    """``train``: the optimiser of every objective."""

    lr: float = LR()
    betas: list[float] = BETA()
    train_encoder: bool


@dataclass
class Online:
    """``online``: the collector loop of the objectives trained from denoising chains (grpo, ppo)."""

    iterations: int = GE0()
    num_scenes: int = GE1()
    group_size: int = GE1()
    shared_noise: bool
    reward_on: Literal["mean", "sample"]
    std_floor: float = GE0()
    epochs: int = GE1()
    grad_clip: float = GT0()
    lr_warmup: int = GE0()
    extra_data: str | list[str] | None
    extra_split: str
    extra_share: float = UNIT()


@dataclass
class Offline:
    """``offline``: the dataset loop of sl and dpo."""

    steps: int = GE0()
    batch_size: int = GE1()
    anchor_data: str | None
    anchor_scenes: int = GE0()
    anchor_weight: float = GE0()


@dataclass
class Inference:
    """``inference``: how the exported planner plans when it is loaded (``load_planner``)."""

    safety_select: bool
    fallback: str | None


@dataclass
class GRPO:
    """``grpo``: DPGRPO (docs/dpgrpo.md)."""

    gamma: float = UNIT()
    alpha: float = GE0()
    regularizer: Literal["bc", "kl", "fkl"]
    regularizer_data: str | None
    regularizer_scenes: int = GE0()
    regularizer_extra_weight: float | None = GE0()
    adv_std_floor: float = GE0()
    rl_steps: int | None = GE1()
    clip_epsilon: float | None = GT0()
    bc_chains: int = GE1()


@dataclass
class PPO:
    """``ppo``: clipped PPO with a critic, GAE and a KL to the reference."""

    gamma: float = UNIT()
    clip_epsilon: float = GT0()
    kl_coef: float = GE0()
    lmbda: float = UNIT()
    critic_warmup: int = GE0()


@dataclass
class DPO:
    """``dpo``: Diffusion-DPO on preference pairs."""

    beta: float = GT0()
    pairs: str | None
    q: int = GE1()


@dataclass
class Refresh:
    steps: int = GE0()
    batch_size: int = GE1()
    lr: float = LR()


@dataclass
class FinetuneEval:
    every: int = GE1()
    k: int = GE1()
    max_scenes: int = GE1()
    test_max_scenes: int = GE1()


@dataclass
class Select:
    every: int = GE0()
    max_ratio: float = GT0()
    metric: Literal["em_ade", "mean_ade", "min_ade"]
    normal_data: str | None
    normal_splits: list[str]
    clip: float | None = GT0()
    max_scenes: int = GE1()
    test_figures: bool


@dataclass
class FinetuneConfig(_Typed):
    """``trajhf_rl.training.finetune.finetune``'s config (defaults: ``configs/finetune.yaml``): the
    shared settings, the optimiser (``train``), the loops (``online``, ``offline``) and one section per
    objective (``grpo``, ``ppo``, ``dpo``).

    Examples:
        >>> cfg = FinetuneConfig.load(["objective=ppo", "ppo.kl_coef=0.05"])
        >>> cfg.objective, cfg.ppo.kl_coef, cfg.grpo.alpha
        ('ppo', 0.05, 0.4)
    """

    CONFIG: typing.ClassVar[str] = "finetune"
    pipeline: str | None
    pretrained: str | None
    data: str | None
    eval_data: str | None
    out: str = OUT()
    seed: int
    data_fraction: float = FRAC()
    objective: str
    reward: Literal["ade", "style_rule", "rm"]
    reward_model: str | None
    reward_form: Literal["raw", "sigmoid", "peak"]
    reward_temperature: float = GT0()
    style: str
    safety: SafetyWeights
    train: Optimiser
    online: Online
    offline: Offline
    grpo: GRPO
    ppo: PPO
    dpo: DPO
    refresh: Refresh
    eval: FinetuneEval
    select: Select
    checkpoint: CheckpointEvery
    inference: Inference
    device: str = DEVICE()
    amp: Amp
    logger: Logger
    threads: Threads = GE1()
    progress: bool
    force_resume: bool


# -- pipeline ---------------------------------------------------------------------------------------


@dataclass
class PipelineData:
    setting: Literal["switch", "normal", "mixture"]
    mixture: str | None
    commonroad_pretrain: Literal["normal", "all"]
    mixture_scenes: int = GE1()
    style_scenes: int = GE1()
    normal_scenes: int = GE1()
    workers: int = GE1()


@dataclass
class PipelineMine:
    reject_below: float = GE0()
    split: str


@dataclass
class SafetyRounds:
    rounds: int = GE0()
    episodes: int = GE1()
    keep_passing: float = UNIT()
    share: float = UNIT()
    weights: dict[str, float]
    duration_s: float = GT0()
    workers: int = GE1()


@dataclass
class PipelineEvaluate:
    k: int = GE1()
    max_scenes: int = GE1()


@dataclass
class PipelineClosedLoop:
    episodes: int = GE0()
    duration_s: float = GT0()
    suite: str
    workers: int = GE1()
    seeds: Literal["test", "tuning"] | int
    bare_rows: bool


@dataclass
class PipelineConfig(_Typed):
    """``trajhf_rl.pipeline.run_pipeline``'s config (defaults: ``configs/pipeline.yaml``). The stage
    sections (``pretrain``, ``reward_model``, ``judge_model``, ``finetune``) hold keys of those entry
    points' configs and are checked against their dataclasses when the pipeline starts.

    The pipeline's effective config layers a preset and the style file's settings under the caller's,
    so it is built by :func:`trajhf_rl.pipeline.pipeline_config`, not by ``load``.

    Examples:
        >>> from trajhf_rl.pipeline import pipeline_config
        >>> cfg = pipeline_config(["preset=fast", "style=defensive"])
        >>> cfg.safety_rounds.rounds, cfg.finetune["alpha"]  # the preset's rounds, the style file's alpha
        (1, 0.4)
    """

    CONFIG: typing.ClassVar[str] = "pipeline"

    @classmethod
    def load(cls, cfg=None):
        raise TypeError(
            "the pipeline's config: trajhf_rl.pipeline.pipeline_config(cfg) (preset and style file layered)"
        )

    style: str
    out: str = OUT()
    seed: int
    preset: str | None
    force_resume: bool
    until: Literal["data", "pretrain", "mine", "reward_model", "judge_model", "finetune"] | None
    threads: Threads = GE1()
    parallel: bool
    device: str = DEVICE()
    amp: Amp
    logger: Logger
    progress: bool
    source: str
    commonroad_dir: str | list[str]
    data: PipelineData
    pretrain: dict[str, Any]
    mine: PipelineMine
    reward_model: dict[str, Any]
    judge_model: dict[str, Any]
    finetune: dict[str, Any]
    safety_rounds: SafetyRounds
    evaluate: PipelineEvaluate
    closed_loop: PipelineClosedLoop


SCHEMAS = {
    "pretrain": PretrainConfig,
    "reward_model": TrainRewardModelConfig,
    "finetune": FinetuneConfig,
    "pipeline": PipelineConfig,
}


# -- checking ---------------------------------------------------------------------------------------


@functools.cache
def _hints(cls) -> dict:
    """Field name -> resolved type of a config dataclass."""
    resolved = typing.get_type_hints(cls)
    return {f.name: resolved[f.name] for f in dataclasses.fields(cls)}


def _describe(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _describe(a) for a in typing.get_args(tp))
    if origin is list:
        return f"a list of {_describe(typing.get_args(tp)[0])}"
    if origin is dict:
        return f"a mapping of {_describe(typing.get_args(tp)[1])}"
    if dataclasses.is_dataclass(tp):
        return "a section"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _check(tp, value, key: str):
    """``value`` as type ``tp`` (ints for floats, whole floats for ints), or a ConfigError naming ``key``."""
    bad = ConfigError(f"{key}={value!r}: expected {_describe(tp)}")
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}={value!r}: '{key}' is a section; set its keys ({key}.KEY=...)")
        return check_config(tp, dict(value), prefix=f"{key}.")
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _check(a, value, key)
            except ConfigError:
                continue
        raise bad
    if origin is Literal:
        if value in typing.get_args(tp):
            return value
        raise bad
    if origin is list:
        if not isinstance(value, list | tuple):
            raise bad
        (item,) = typing.get_args(tp)
        return [_check(item, v, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise bad
        kt, vt = typing.get_args(tp) or (str, Any)
        return {_check(kt, k, f"{key}"): _check(vt, v, f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if tp is int:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise bad
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        return float(value)
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, bool | Mapping | list | tuple) or value is None:
            raise bad
        return str(value)  # a number or a path given where a string is expected
    raise TypeError(f"config schema: unsupported type {tp!r} for {key}")


def check_config(schema, cfg: Mapping, *, prefix: str = "") -> dict:
    """``cfg`` checked against the dataclass ``schema``: the same keys (none unknown, none missing) with
    values of the declared types; returns the values coerced (``1`` for a float field is ``1.0``).

    Examples:
        >>> check_config(Refresh, {"steps": 10.0, "batch_size": 4, "lr": 1})
        {'steps': 10, 'batch_size': 4, 'lr': 1.0}
        >>> check_config(Refresh, {"steps": "ten", "batch_size": 4, "lr": 1e-4})
        Traceback (most recent call last):
        ...
        trajhf_rl.training.config.ConfigError: steps='ten': expected an integer
    """
    hints = _hints(schema)
    unknown = sorted(set(cfg) - set(hints))
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(prefix + k for k in unknown)} (known: {', '.join(hints)})")
    missing = [k for k in hints if k not in cfg]
    if missing:
        raise ConfigError(f"missing key(s) {', '.join(prefix + k for k in missing)}")
    out = {k: _check(tp, cfg[k], prefix + k) for k, tp in hints.items()}
    for f in dataclasses.fields(schema):
        says, ok = f.metadata.get("says"), f.metadata.get("ok")
        if ok is None or out[f.name] is None or out[f.name] == "auto":
            continue
        values = out[f.name] if isinstance(out[f.name], list) else [out[f.name]]
        for v in values:
            if not ok(v):
                raise ConfigError(f"{prefix}{f.name}={v!r}: must be {says}")
    return out


def _build(cls, data: dict):
    kw = {}
    for k, tp in _hints(cls).items():
        kw[k] = _build(tp, data[k]) if dataclasses.is_dataclass(tp) else data[k]
    return cls(**kw)
