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
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Union

from trajhf_rl.training.config import ConfigError

Amp = Literal["none", "bf16"]
Logger = Literal["csv", "tensorboard", "wandb", "mlflow", "trackio"]
Threads = Union[int, Literal["auto"]]  # noqa: UP007  (a Literal in a | union reads badly in the errors)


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
    dim: int
    depth: int
    heads: int
    T: int
    schedule: Literal["cosine", "linear"]
    variance: Literal["posterior", "beta"]
    clip_x0: float
    bev_channels: list[int]
    use_bev: bool
    use_agents: bool
    use_lanes: bool
    compile: bool


@dataclass
class PretrainTrain:
    steps: int
    batch_size: int
    lr: float
    weight_decay: float
    grad_clip: float
    num_threads: Threads
    device: str
    amp: Amp


@dataclass
class EvalEvery:
    every: int
    k: int
    max_scenes: int


@dataclass
class CheckpointEvery:
    every: int


@dataclass
class Distributed:
    backend: str | None
    timeout_s: float


@dataclass
class PretrainConfig(_Typed):
    """``trajhf_rl.training.pretrain.pretrain``'s config (defaults: ``configs/pretrain.yaml``).

    Examples:
        >>> PretrainConfig.load(["train.steps=10"]).train.steps
        10
    """

    CONFIG: typing.ClassVar[str] = "pretrain"
    data: str
    out: str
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
    epochs: int
    lr: float
    batch_size: int
    delta: float
    smooth_weight: float


@dataclass
class RewardModelSection:
    dim: int
    heads: int
    hidden: int
    style_features: bool
    margin: float
    lr: float
    batch_size: int
    epochs: int
    patience: int
    freeze_encoder: bool
    weight_decay: float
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
    out: str
    seed: int
    q: int
    data_fraction: float
    autoencoder: Autoencoder
    reward_model: RewardModelSection
    device: str
    amp: Amp
    cv_folds: int
    logger: Logger
    threads: Threads
    progress: bool


# -- finetune ---------------------------------------------------------------------------------------


@dataclass
class SafetyWeights:
    collision: float
    drivable_area: float
    ttc: float
    comfort: float


@dataclass
class Optimiser:
    """``train``: the optimiser of every objective."""

    lr: float
    betas: list[float]
    train_encoder: bool


@dataclass
class Online:
    """``online``: the collector loop of the objectives trained from denoising chains (grpo, ppo)."""

    iterations: int
    num_scenes: int
    group_size: int
    shared_noise: bool
    reward_on: Literal["mean", "sample"]
    std_floor: float
    epochs: int
    grad_clip: float
    lr_warmup: int
    extra_data: str | list[str] | None
    extra_split: str
    extra_share: float


@dataclass
class Offline:
    """``offline``: the dataset loop of sl and dpo."""

    steps: int
    batch_size: int


@dataclass
class GRPO:
    """``grpo``: DPGRPO (docs/dpgrpo.md)."""

    gamma: float
    alpha: float
    regularizer: Literal["bc", "kl", "fkl"]
    regularizer_data: str | None
    regularizer_scenes: int
    regularizer_extra_weight: float | None
    adv_std_floor: float
    rl_steps: int | None
    clip_epsilon: float | None
    bc_chains: int


@dataclass
class PPO:
    """``ppo``: clipped PPO with a critic, GAE and a KL to the reference."""

    gamma: float
    clip_epsilon: float
    kl_coef: float
    lmbda: float
    critic_warmup: int


@dataclass
class DPO:
    """``dpo``: Diffusion-DPO on preference pairs."""

    beta: float
    pairs: str | None
    q: int


@dataclass
class Refresh:
    steps: int
    batch_size: int
    lr: float


@dataclass
class FinetuneEval:
    every: int
    k: int
    max_scenes: int
    test_max_scenes: int


@dataclass
class Select:
    every: int
    max_ratio: float
    metric: Literal["em_ade", "mean_ade", "min_ade"]
    normal_data: str | None
    normal_splits: list[str]
    clip: float | None
    max_scenes: int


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
    out: str
    seed: int
    data_fraction: float
    objective: str
    reward: Literal["ade", "style_rule", "rm"]
    reward_model: str | None
    reward_form: Literal["raw", "sigmoid", "peak"]
    reward_temperature: float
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
    device: str
    amp: Amp
    logger: Logger
    threads: Threads
    progress: bool
    force_resume: bool


# -- pipeline ---------------------------------------------------------------------------------------


@dataclass
class PipelineData:
    setting: Literal["switch", "normal", "mixture"]
    mixture: str | None
    commonroad_pretrain: Literal["normal", "all"]
    mixture_scenes: int
    style_scenes: int
    normal_scenes: int
    workers: int


@dataclass
class PipelineMine:
    reject_below: float
    split: str


@dataclass
class SafetyRounds:
    rounds: int
    episodes: int
    keep_passing: float
    share: float
    weights: dict[str, float]
    duration_s: float
    workers: int


@dataclass
class PipelineEvaluate:
    k: int
    max_scenes: int


@dataclass
class PipelineClosedLoop:
    episodes: int
    duration_s: float
    suite: str
    workers: int
    safety_select: bool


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
    out: str
    seed: int
    preset: str | None
    force_resume: bool
    until: Literal["data", "pretrain", "mine", "reward_model", "judge_model", "finetune"] | None
    threads: Threads
    parallel: bool
    device: str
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
        if isinstance(value, str) and str not in args:  # "2" for int | 'auto': the text of an override
            from trajhf_rl.training.config import parse_value

            parsed = parse_value(value)
            value = parsed if not isinstance(parsed, str) else value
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
        >>> check_config(Offline, {"steps": 10.0, "batch_size": 4})
        {'steps': 10, 'batch_size': 4}
        >>> check_config(Offline, {"steps": "ten", "batch_size": 4})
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
    return {k: _check(tp, cfg[k], prefix + k) for k, tp in hints.items()}


def _build(cls, data: dict):
    kw = {}
    for k, tp in _hints(cls).items():
        kw[k] = _build(tp, data[k]) if dataclasses.is_dataclass(tp) else data[k]
    return cls(**kw)
