"""Finetune a pretrained diffusion planner toward a style: DPGRPO, PPO, Diffusion-DPO or SL.

    from trajhf_rl.training.finetune import finetune
    summary = finetune({"pretrained": "runs/p/pretrain/model", "data": "runs/p/dp", "objective": "grpo"})

    trajhf-rl train finetune pretrained=DIR data=DIR [objective=grpo|ppo|dpo|sl] [key=value ...]
    python recipes/finetune/finetune.py [key=value ...]                   (--help: the keys and defaults)

Top to bottom: config -> pretrained planner -> reward -> (online objectives: DenoisingEnv + policy,
trajhf_rl.training.builders) -> the objective (trajhf_rl.objectives.factory.make_objective: its loss,
estimator, parameters and data; the reference is copied from the pretrained weights) -> optimiser ->
logger -> resume -> the objective's loop (a TorchRL collector for grpo/ppo, the dataset for sl/dpo)
-> supervised refresh (online objectives) -> export ``out/model``. Every step is
trajhf_rl.training.loop.optimizer_step. Logs: train/reward_mean, train/kl_ref, train/loss_objective
(the policy term, every objective), train/loss_*, eval/min_ade..., time/collect, time/advantage,
time/loss, time/backward. Killed runs resume from ``out/ckpt/last.pt``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tqdm.auto import tqdm

from trajhf_rl import jsonio
from trajhf_rl.data.dataset import SceneDataset, counterfactual_scenes
from trajhf_rl.device import autocast, check_amp, resolve_device
from trajhf_rl.envs.rewards import (
    AnchoredReward,
    NegativeADEReward,
    RewardModelReward,
    SceneWeightedReward,
    StyleRuleReward,
)
from trajhf_rl.evaluation.metrics import displacement_metrics
from trajhf_rl.evaluation.planner_eval import evaluate_planner
from trajhf_rl.evaluation.rewards_eval import mean_reward_of_samples
from trajhf_rl.keys import PREF, SCENE
from trajhf_rl.modules.planner import DiffusionPlanner, inference_settings, load_planner
from trajhf_rl.modules.reward_model import load_reward_model
from trajhf_rl.objectives.factory import ObjectiveContext, check_losses, make_objective, objective_spec
from trajhf_rl.safety import SafetyReward
from trajhf_rl.training.builders import make_collector, make_env_and_policy, make_regularizer_source, make_rl_source
from trajhf_rl.training.config import resolve_config
from trajhf_rl.training.distributed import cleanup, init_distributed, shard_batch
from trajhf_rl.training.entrypoints import config_path
from trajhf_rl.training.loop import optimizer_step
from trajhf_rl.training.schema import FinetuneConfig
from trajhf_rl.training.selection import CheckpointSelector
from trajhf_rl.training.state import (
    epoch_batches,
    load_state,
    make_logger,
    make_optimizer,
    record_config,
    save_state,
    seed_everything,
    truncate_csv_logs,
)
from trajhf_rl.training.threads import apply_threads, threads_summary, tick

DEFAULT_CONFIG = config_path("finetune")


def offline_stage(cfg, obj, opt, planner, info, logger, it, steps, seed, checkpoint, evaluate_fn, select_fn) -> int:
    """An offline objective (SL: eps-MSE on D_p; DPO: pairs) for ``steps`` steps over ``obj.data``;
    ``select_fn(step)`` is the checkpoint selection's check (every ``select.every`` steps and at the end)."""
    every_select = int(cfg["select"]["every"])
    data, device = obj.data, next(planner.parameters()).device
    n = data.batch_size[0]
    bs = min(int(cfg["offline"]["batch_size"]), n)
    bs -= bs % info.world_size
    order = [b for e in range(steps) for b in epoch_batches(n, bs, seed, e)]
    for step in tqdm(range(it, steps), desc=obj.name, disable=not cfg["progress"] or not info.is_main):
        planner.train()
        with autocast(device, cfg["amp"]):
            out = obj.loss(data[shard_batch(order[step], info)].to(device))
        if step == it:
            check_losses(obj.name, out)
        optimizer_step(obj.total(out, step), opt, obj.params, info=info, where=_where(obj.name, step + 1, order[step]))
        it = step + 1
        m = {f"train/{k}": v.item() for k, v in out.items()}
        if info.is_main and (it % int(cfg["eval"]["every"]) == 0 or it == steps):
            m.update(evaluate_fn())
        if every_select > 0 and (it % every_select == 0 or it == steps):
            m.update(select_fn(it))
        logger.log_metrics(m, step=it)
        if it % int(cfg["checkpoint"]["every"]) == 0:
            checkpoint()
    return it


def _where(what: str, step: int, idx) -> str:
    """A training step and the scenes of its batch, for the error of a non-finite loss."""
    idx = [int(i) for i in idx]
    shown = ", ".join(map(str, idx[:4])) + (", ..." if len(idx) > 4 else "")
    return f"{what} step {step} (batch of {len(idx)} scenes: {shown})"


def train_tail(path: Path, iterations: int, last: int = 10) -> dict:
    """Means of the training diagnostics (reward, KL to the reference, group std, losses) over the last
    ``last`` RL iterations (a resumed run may have logged an iteration twice: the latest entry counts)."""
    if not path.is_file():
        return {}
    rows: dict[int, dict] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            rows[int(r["it"])] = r
    keep = [rows[i] for i in sorted(rows) if i > iterations - last]
    keys = sorted({k for r in keep for k in r if k != "it"})
    return {k.removeprefix("train/"): sum(r[k] for r in keep if k in r) / sum(k in r for r in keep) for k in keys}


class _NullLogger:
    """What ranks other than 0 log to: nothing."""

    def log_metrics(self, *args, **kwargs) -> None:
        pass


def make_reward(cfg: dict, device: torch.device | None = None):
    """The base reward (``reward``), in the form ``reward_form`` against the scene's ground truth,
    with the ``safety`` terms' penalties added when any weight is set."""
    if cfg["reward"] == "ade":
        base = NegativeADEReward()
    elif cfg["reward"] == "style_rule":
        base = StyleRuleReward(cfg["style"])
    elif cfg["reward"] == "rm":
        if not cfg.get("reward_model"):
            raise ValueError("reward=rm needs reward_model=<reward-model checkpoint folder>")
        base = RewardModelReward(load_reward_model(cfg["reward_model"]).to(device or "cpu"), normalize=True)
    else:
        raise ValueError(f"unknown reward {cfg['reward']!r} (expected 'ade', 'style_rule' or 'rm')")
    form = str(cfg["reward_form"])
    if form != "raw":
        base = AnchoredReward(base, form=form, temperature=float(cfg["reward_temperature"]))
    if cfg["online"].get("extra_data"):  # extra RL scenes (weight 0): the style reward on D_p's scenes only
        base = SceneWeightedReward(base)
    weights = {k: float(w) for k, w in (cfg.get("safety") or {}).items() if w}
    if weights:  # r = r_style + sum_i w_i (s_i - 1) (docs/safety.md)
        return SafetyReward(base, weights)
    return base


def evaluate(planner, scenes, reward, cfg, prefix: str = "eval", max_scenes: int | None = None) -> dict:
    n = min(int(max_scenes or cfg["eval"]["max_scenes"]), scenes.batch_size[0])
    sub = scenes[:n]
    outs: list = []
    res = evaluate_planner(
        planner,
        (sub[i : i + 64] for i in range(0, n, 64)),
        k=int(cfg["eval"]["k"]),
        seed=0,
        with_diversity=False,
        outputs=outs,
    )
    res["reward_mean"] = mean_reward_of_samples(sub, torch.cat([o.get("samples") for o in outs]), reward)
    return {f"{prefix}/{k}": v for k, v in res.items() if k != "scenes"}


def make_selection(cfg: dict, planner, style_val, style_test=None):
    """The checkpoint selector and its check, or (None, None) with ``select.every`` 0.

    The check samples K plans per scene with a fixed seed (the same noise at every check) and returns
    the style-val ``select.metric`` and the normal figure: the mean over normal-driving scenes of the
    minADE clipped at ``select.clip`` metres (a scene whose normal mode is lost counts ``clip``, however
    far its samples went, so a few scenes the pretrained planner already misses do not hide it; null:
    the plain mean minADE, the figure the normal test splits report).

    With ``select.test_figures`` each check also records, never to select by, the test split's figures
    (``style_test``, first ``select.max_scenes`` scenes): ``test_style`` (the same metric) and, where the
    scenes carry the normal counterfactual future, ``test_normal_future`` (plain mean minADE against
    it), else ``test_normal`` (the normal dataset's test split, plain mean minADE; recorded driving):
    one point per check of the trade-off frontier.
    """
    sc = cfg["select"]
    every = int(sc["every"])
    if every <= 0:
        return None, None
    metric = str(sc["metric"])  # em_ade | mean_ade | min_ade (FinetuneConfig checks it)
    path = sc["normal_data"] or cfg["grpo"]["regularizer_data"]
    if not path:
        raise ValueError(
            "select.every > 0 needs select.normal_data= (or grpo.regularizer_data=): a normal-driving dataset"
        )
    nds = SceneDataset(path)
    if nds.schema != planner.schema:
        raise ValueError(f"select.normal_data={path}: scene schema differs from the planner's")
    splits = [str(x) for x in sc["normal_splits"]]
    n, k = int(sc["max_scenes"]), int(cfg["eval"]["k"])
    clip = float("inf") if sc["clip"] is None else float(sc["clip"])  # null: the plain minADE
    normal = torch.cat([nds.split(x) for x in splits])[:n]
    style = style_val[: min(n, style_val.batch_size[0])]

    @torch.no_grad()
    def per_scene(scenes) -> dict:
        planner.eval()
        g = torch.Generator(device=next(planner.parameters()).device).manual_seed(0)
        rows = []
        for i in range(0, scenes.batch_size[0], 64):
            b = scenes[i : i + 64].to(g.device)
            out = planner.plan(b, k, generator=g)
            m = displacement_metrics(out.get("samples"), b.get(SCENE.future))
            m.set("em_ade", displacement_metrics(out.get("plan").unsqueeze(1), b.get(SCENE.future)).get("mean_ade"))
            rows.append(m)
        return torch.cat(rows)

    tests: dict = {}
    if sc["test_figures"] and style_test is not None:
        tests["test_style"] = (style_test[:n], metric)
        if PREF.counterfactual in style_test.keys(include_nested=True):
            tests["test_normal_future"] = (counterfactual_scenes(style_test[:n], "select test split"), "min_ade")
        else:  # recorded driving has no counterfactual: the normal-driving dataset's test split instead
            tests["test_normal"] = (nds.split("test")[:n], "min_ade")

    def figures() -> dict:
        out = {
            "style": per_scene(style).get(metric).mean().item(),
            "normal": per_scene(normal).get("min_ade").clamp(max=clip).mean().item(),
        }
        out["extra"] = {key: per_scene(sc_).get(m).mean().item() for key, (sc_, m) in tests.items()}
        return out

    return CheckpointSelector(float(sc["max_ratio"])), figures


def resolve_inputs(cfg: dict) -> dict:
    """Fill ``pretrained``, ``data``, ``reward_model`` (for reward=rm) and ``eval_data`` left null from
    the style's pipeline folder (``pipeline`` formatted with ``style``), so ``style=`` selects them.
    ``eval_data`` comes from the folder only with ``data`` (an explicit ``data=`` is scored on its own
    test split)."""
    need = [k for k in ("pretrained", "data") if not cfg.get(k)]
    if not cfg.get("data") and not cfg.get("eval_data"):  # an explicit data= keeps its own test split
        need.append("eval_data")
    if cfg["reward"] == "rm" and not cfg.get("reward_model"):
        need.append("reward_model")
    if not need:
        return cfg
    if not cfg.get("pipeline"):
        missing = [k for k in need if k != "eval_data"]
        if missing:
            raise ValueError(f"set {', '.join(f'{k}=' for k in missing)} or style= with a pipeline folder")
        return cfg
    base = Path(str(cfg["pipeline"]).format(style=cfg["style"]))
    paths = {
        "pretrained": base / "pretrain" / "model",
        "data": base / "dp_rl" if (base / "dp_rl").exists() else base / "dp",  # RL's half when D_p was split
        "reward_model": base / "reward_model" / "model",
        "eval_data": base / "data" / str(cfg["style"]),
    }
    for k in need:
        if not paths[k].exists():
            if k == "eval_data":
                continue  # the data's own test split then
            raise FileNotFoundError(
                f"{k}: not given and {paths[k]} does not exist (run `trajhf-rl pipeline --style {cfg['style']}` "
                f"or set {k}=)"
            )
        cfg[k] = str(paths[k])
    return cfg


def finetune(cfg: Mapping | Sequence[str] | None = None) -> dict:
    """Finetune the pretrained planner ``cfg["pretrained"]`` with ``cfg["objective"]`` and export it to
    ``<out>/model``; the run's summary (before/after evaluations, selection, timings), also written to
    ``<out>/summary.json``. ``cfg``: overrides of the finetune config (``trajhf_rl/configs/finetune.yaml``)
    as a mapping of dotted keys or sections, or a ``key=value`` list; a killed run resumes."""
    cfg = resolve_inputs(resolve_config(DEFAULT_CONFIG, cfg, schema=FinetuneConfig))
    spec = objective_spec(cfg["objective"])
    export_inference = inference_settings(bool(cfg["inference"]["safety_select"]), cfg["inference"].get("fallback"))
    tuner = apply_threads(cfg["threads"], every=20, probe=2)  # "auto": ThreadTuner, ticked once per iteration
    info = init_distributed(None, float((cfg.get("distributed") or {}).get("timeout_s", 600)))
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    seed = int(cfg["seed"])
    seed_everything(seed)
    tc, oc = cfg["train"], cfg["online"]

    # models and data
    device = resolve_device(cfg["device"], info.local_rank)
    amp = check_amp(cfg["amp"])
    planner = load_planner(cfg["pretrained"], safety_select=False).to(device)
    if not isinstance(planner, DiffusionPlanner):
        raise ValueError(f"{cfg['pretrained']}: finetuning needs a diffusion planner, got {type(planner).__name__}")
    ds = SceneDataset(cfg["data"])
    if ds.schema != planner.schema:
        raise ValueError(f"{cfg['data']}: scene schema differs from the planner's")
    train, val, test = ds.split("train"), ds.split("val"), ds.split("test")
    style_val = val
    if cfg.get("eval_data"):  # e.g. the style's full test split rather than D_p's
        eds = SceneDataset(cfg["eval_data"])
        if eds.schema != planner.schema:
            raise ValueError(f"{cfg['eval_data']}: scene schema differs from the planner's")
        test, style_val = eds.split("test"), eds.split("val")
    frac = float(cfg["data_fraction"])  # in (0, 1]: the typed config's range
    if frac < 1.0:  # the data-scale ablation: a seeded subset of the train split (RL scenes, SL/DPO data, refresh)
        n = train.batch_size[0]
        keep = torch.randperm(n, generator=torch.Generator().manual_seed(seed + 5))[: max(1, round(frac * n))]
        train = train[keep.sort().values]
    reward = make_reward(cfg, device)
    for p in planner.encoder.parameters():
        p.requires_grad_(bool(tc["train_encoder"]))

    # environment and policy (online objectives), the objective (its reference is the pretrained weights)
    env = policy = reg_source = None
    if spec.online:
        # every rank collects its own scenes and noise
        env_seed = seed + 1000 * info.rank
        rl_scenes = make_rl_source(cfg, train, planner.schema, seed=env_seed)
        env, policy = make_env_and_policy(cfg, planner, rl_scenes, reward, device=device, seed=env_seed, amp=amp)
        reg_source = make_regularizer_source(cfg, planner.schema, seed=seed, rank=info.rank)
    ctx = ObjectiveContext(cfg, planner, train, policy, device, seed, info.rank, reg_source)
    obj = make_objective(cfg["objective"], ctx)
    opt = make_optimizer(obj.params, lr=float(tc["lr"]), betas=tuple(tc.get("betas") or (0.9, 0.999)))
    logger = make_logger(cfg["logger"], out, "logs") if info.is_main else _NullLogger()
    selector, select_figures = make_selection(cfg, planner, style_val, test)

    def select_check(iteration: int) -> dict:
        """Score the current weights on the selection splits and let the selector keep them (on every rank:
        the weights and the evaluation noise are the same, so every rank keeps the same checkpoint)."""
        if selector is None:
            return {}
        f = select_figures()
        kept = selector.consider(iteration, style=f["style"], normal=f["normal"], module=planner, extra=f["extra"])
        m = {"select/style": f["style"], "select/normal_min_ade": f["normal"], "select/kept": float(kept)}
        return m | {f"select/{k}": v for k, v in f["extra"].items()}

    if info.is_main:
        record_config(out, cfg, force=bool(cfg["force_resume"]))

    # resume
    it, stage, refresh_step = 0, "rl", 0
    before: dict = {}
    state = load_state(out / "ckpt" / "last.pt")
    if state is not None:
        planner.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        if env is not None:
            env.rng.set_state(state["env_rng"])
            env.source.generator.set_state(state["source_rng"])
        obj.load_state_dict(state.get("objective") or {})
        if selector is not None and state.get("selector") is not None:
            selector.load_state_dict(state["selector"])
        if reg_source is not None and state.get("reg_rng") is not None:
            reg_source.generator.set_state(state["reg_rng"])
        it, stage, refresh_step, before = state["iteration"], state["stage"], state["refresh_step"], state["before"]
        if info.is_main:
            truncate_csv_logs(out / "logs", it + refresh_step)
    elif info.is_main:  # evaluations run on rank 0 (the others wait at their first gradient all-reduce)
        before = evaluate(planner, val, reward, cfg)
        logger.log_metrics(before, step=0)
        before.update(evaluate(planner, test, reward, cfg, "test", cfg["eval"]["test_max_scenes"]))
    if state is None and selector is not None:  # the pretrained weights: the first candidate and the normal bound
        logger.log_metrics(select_check(0), step=0)

    def checkpoint() -> None:
        if not info.is_main:
            return
        save_state(
            out / "ckpt" / "last.pt",
            {
                "model": planner.state_dict(),
                "optimizer": opt.state_dict(),
                "env_rng": env.rng.get_state() if env is not None else None,
                "source_rng": env.source.generator.get_state() if env is not None else None,
                "objective": obj.state_dict(),
                "reg_rng": reg_source.generator.get_state() if reg_source is not None else None,
                "selector": selector.state_dict() if selector is not None else None,
                "iteration": it,
                "stage": stage,
                "refresh_step": refresh_step,
                "before": before,
            },
        )

    iterations = int(oc["iterations"]) if spec.online else int(cfg["offline"]["steps"])
    if stage == "rl" and it < iterations and not spec.online:
        it = offline_stage(
            cfg,
            obj,
            opt,
            planner,
            info,
            logger,
            it,
            iterations,
            seed,
            checkpoint,
            lambda: evaluate(planner, val, reward, cfg),
            select_check,
        )
    if stage == "rl" and it < iterations and spec.online:
        collector = make_collector(env, policy, iterations - it)
        warmup = int(oc.get("lr_warmup", 0) or 0)
        bar = tqdm(total=iterations, initial=it, desc=obj.name, disable=not cfg["progress"] or not info.is_main)
        tail_file = out / "train_tail.jsonl"  # the last iterations' diagnostics, for summary.json
        t_collect = time.perf_counter()
        for batch in collector:
            tick(tuner)  # (the tick after a batch: the collection of the next one runs under the new setting)
            m: dict = {"time/collect": time.perf_counter() - t_collect}
            t0 = time.perf_counter()
            obj.estimator(batch)
            m["time/advantage"] = time.perf_counter() - t0
            if warmup > 0:  # linear warm-up: Adam's first updates are ~lr per parameter whatever the signal
                for g in opt.param_groups:
                    g["lr"] = float(tc["lr"]) * min(1.0, (it + 1) / warmup)
            for _ in range(int(oc["epochs"])):
                t0 = time.perf_counter()
                losses = obj.loss(batch)
                if m.get("time/loss") is None:
                    check_losses(obj.name, losses)
                total = obj.total(losses, it)
                m["time/loss"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                optimizer_step(
                    total,
                    opt,
                    obj.params,
                    info=info,
                    grad_clip=float(oc["grad_clip"]),
                    where=f"{obj.name} iteration {it + 1}",
                )
                m["time/backward"] = time.perf_counter() - t0
            it += 1
            m["train/lr"] = float(opt.param_groups[0]["lr"])
            m.update({f"train/{k}": v.item() for k, v in losses.items()})
            m["train/reward_mean"] = batch.get(("next", "reward"))[..., -1, 0].mean().item()
            if isinstance(reward, SafetyReward):  # the batch's pass rate of each term and its style reward
                m.update({f"train/safety_{k}": v for k, v in reward.last.items()})
            if "reward_group_std" in batch.keys():
                m["train/reward_group_std"] = batch.get("reward_group_std")[..., -1, 0].mean().item()
            if info.is_main and (it % int(cfg["eval"]["every"]) == 0 or it == iterations):
                m.update(evaluate(planner, val, reward, cfg))
            if selector is not None and (it % int(cfg["select"]["every"]) == 0 or it == iterations):
                m.update(select_check(it))
            logger.log_metrics(m, step=it)
            if info.is_main:
                with open(tail_file, "a") as f:
                    f.write(json.dumps({"it": it, **{k: v for k, v in m.items() if k.startswith("train/")}}) + "\n")
            bar.update(1)
            shown = {"reward": f"{m['train/reward_mean']:.3f}"}
            if "train/kl_ref" in m:
                shown["kl"] = f"{m['train/kl_ref']:.3f}"
            bar.set_postfix(shown)
            if it % int(cfg["checkpoint"]["every"]) == 0:
                checkpoint()
            t_collect = time.perf_counter()
        collector.shutdown()
        bar.close()
    if stage == "rl":
        if selector is not None:  # the selected weights go on to the refresh and the export
            if info.is_main:  # the last iterate beside them (last_model/): what the run gives without the selection
                planner.save_pretrained(
                    out / "last_model",
                    extra={
                        "finetuned_from": str(cfg["pretrained"]),
                        "objective": obj.name,
                        "weights": "last iterate",
                        "inference": export_inference,
                    },
                )
            selector.restore(planner)
        stage = "refresh"
        checkpoint()

    # supervised refresh: eps-MSE on the preference scenes (the style train split), after RL only
    rc = cfg["refresh"]
    n_refresh = int(rc["steps"]) if spec.online else 0
    if stage == "refresh" and refresh_step < n_refresh:
        ropt = make_optimizer(obj.params, lr=float(rc["lr"]))
        g = torch.Generator(device=device).manual_seed(seed + 11 + refresh_step)
        bs = min(int(rc["batch_size"]), train.batch_size[0])
        bs -= bs % info.world_size
        order = [b for e in range(n_refresh) for b in epoch_batches(train.batch_size[0], bs, seed, e)]
        for step in range(refresh_step, n_refresh):
            tick(tuner)
            planner.train()
            with autocast(device, amp):
                loss = planner.eps_loss(train[shard_batch(order[step], info)].to(device), generator=g).mean()
            optimizer_step(loss, ropt, obj.params, info=info, where=_where("refresh", step + 1, order[step]))
            logger.log_metrics({"refresh/loss": loss.item()}, step=iterations + step + 1)
        refresh_step = n_refresh
    stage = "done"
    checkpoint()
    if not info.is_main:
        cleanup(info)
        return {"rank": info.rank, "iterations": iterations}
    after = evaluate(planner, val, reward, cfg)
    after.update(evaluate(planner, test, reward, cfg, "test", cfg["eval"]["test_max_scenes"]))
    logger.log_metrics({k.replace("eval/", "final/"): v for k, v in after.items()}, step=iterations + n_refresh)
    planner.save_pretrained(
        out / "model",
        extra={
            "finetuned_from": str(cfg["pretrained"]),
            "objective": obj.name,
            "reward": cfg["reward"],
            "data": str(cfg["data"]),
            "inference": export_inference,
        },
    )
    summary = {
        "objective": obj.name,
        "before": before,
        "after": after,
        "iterations": iterations,
        "refresh_steps": n_refresh,
        "train_final": train_tail(out / "train_tail.jsonl", iterations),
        "threads": threads_summary(tuner),
    }
    if selector is not None:
        summary["selection"] = selector.summary()
    (out / "summary.json").write_text(jsonio.dumps(summary, indent=2))
    cleanup(info)
    return summary
