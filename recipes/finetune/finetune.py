"""Finetune a pretrained diffusion planner with DPGRPO (TorchRL collector + group-relative loss).

    python recipes/finetune/finetune.py pretrained=DIR data=DIR [key=value ...]   (see config.yaml)

Top to bottom: config -> pretrained planner -> reward -> scene cache, DenoisingEnv, policy ->
Collector -> advantage + loss (the reference is copied from the pretrained weights) ->
optimiser -> logger -> resume -> RL loop -> supervised refresh -> export ``out/model``.
Logs: train/reward_mean, train/kl_ref, train/loss_*, eval/min_ade..., time/collect, time/advantage,
time/loss, time/backward. Killed runs resume from ``out/ckpt/last.pt``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from tqdm.auto import tqdm

from trajhf_rl import jsonio
from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.envs.denoising import DenoisingEnv, SceneSource, make_policy
from trajhf_rl.envs.rewards import AnchoredReward, NegativeADEReward, RewardModelReward, StyleRuleReward
from trajhf_rl.envs.scene_cache import SceneCache
from trajhf_rl.evaluation.planner_eval import evaluate_planner
from trajhf_rl.evaluation.rewards_eval import mean_reward_of_samples
from trajhf_rl.modules.planner import DiffusionPlanner, load_planner
from trajhf_rl.modules.reward_model import load_reward_model
from trajhf_rl.objectives.ddpm import DDPMLoss
from trajhf_rl.objectives.dpo import DiffusionDPOLoss
from trajhf_rl.objectives.grpo import DPGRPOLoss, GroupRelativeAdvantage
from trajhf_rl.objectives.ppo import PPOWithReferenceKL, make_critic
from trajhf_rl.preferences.pairs import build_pairs, planner_samples
from trajhf_rl.training.config import load_config
from trajhf_rl.training.device import autocast, check_amp, resolve_device
from trajhf_rl.training.distributed import average_gradients, cleanup, init_distributed, shard_batch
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

DEFAULT_CONFIG = Path(__file__).with_name("config.yaml")


OBJECTIVES = ("grpo", "ppo", "dpo", "sl")


def offline_stage(cfg, objective, planner, train, params, opt, info, logger, it, steps, seed, checkpoint, evaluate_fn):
    """SL (eps-MSE on the style scenes D_p) or Diffusion-DPO (on preference pairs) for ``steps`` steps."""
    oc = cfg["offline"]
    device = next(planner.parameters()).device
    g = torch.Generator(device=device).manual_seed(seed + 13)
    if objective == "sl":
        loss_fn, data = DDPMLoss(planner, generator=g), train
    else:
        if cfg["dpo"].get("pairs"):
            data = TensorDict.load_memmap(cfg["dpo"]["pairs"])
        else:  # pairs from D_p: the style trajectory beats a pretrained-planner sample
            data = build_pairs(train, planner_samples(planner, train, int(cfg["dpo"]["q"]), seed=seed), None)
        loss_fn = DiffusionDPOLoss(planner, beta=float(cfg["dpo"]["beta"]), generator=g)
    n = data.batch_size[0]
    bs = min(int(oc["batch_size"]), n)
    bs -= bs % info.world_size
    order = [b for e in range(steps) for b in epoch_batches(n, bs, seed, e)]
    for step in tqdm(range(it, steps), desc=objective, disable=not cfg["progress"] or not info.is_main):
        planner.train()
        with autocast(device, cfg["amp"]):
            out = loss_fn(data[shard_batch(order[step], info)].to(device))
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        average_gradients(params, info)
        opt.step()
        it = step + 1
        m = {f"train/{k}": v.item() for k, v in out.items()}
        if info.is_main and (it % int(cfg["eval"]["every"]) == 0 or it == steps):
            m.update(evaluate_fn())
        logger.log_metrics(m, step=it)
        if it % int(cfg["checkpoint"]["every"]) == 0:
            checkpoint()
    return it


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
    """The base reward (``reward``), in the form ``grpo.reward_form`` against the scene's ground truth."""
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
    form = str(cfg["grpo"].get("reward_form", "raw"))
    if form == "raw":
        return base
    return AnchoredReward(base, form=form, temperature=float(cfg["grpo"].get("reward_temperature", 1.0)))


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


def main(argv: list[str] | None = None) -> dict:
    cfg = resolve_inputs(load_config(DEFAULT_CONFIG, sys.argv[1:] if argv is None else argv))
    objective = cfg["objective"]
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    torch.set_num_threads(int(cfg["threads"]))
    info = init_distributed(None, float((cfg.get("distributed") or {}).get("timeout_s", 600)))
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    seed = int(cfg["seed"])
    seed_everything(seed)
    gc = cfg["grpo"]

    # models and data
    device = resolve_device(cfg.get("device", "cpu"), info.local_rank)
    amp = check_amp(cfg.get("amp", "none"))
    planner = load_planner(cfg["pretrained"]).to(device)
    if not isinstance(planner, DiffusionPlanner):
        raise ValueError(f"{cfg['pretrained']}: DPGRPO needs a diffusion planner, got {type(planner).__name__}")
    ds = SceneDataset(cfg["data"])
    if ds.schema != planner.schema:
        raise ValueError(f"{cfg['data']}: scene schema differs from the planner's")
    train, val, test = ds.split("train"), ds.split("val"), ds.split("test")
    if cfg.get("eval_data"):  # e.g. the style's full test split rather than D_p's
        eds = SceneDataset(cfg["eval_data"])
        if eds.schema != planner.schema:
            raise ValueError(f"{cfg['eval_data']}: scene schema differs from the planner's")
        test = eds.split("test")
    frac = float(cfg.get("data_fraction", 1.0))
    if not 0.0 < frac <= 1.0:
        raise ValueError(f"data_fraction must be in (0, 1], got {frac}")
    if frac < 1.0:  # the data-scale ablation: a seeded subset of the train split (RL scenes, SL/DPO data, refresh)
        n = train.batch_size[0]
        keep = torch.randperm(n, generator=torch.Generator().manual_seed(seed + 5))[: max(1, round(frac * n))]
        train = train[keep.sort().values]
    reward = make_reward(cfg, device)
    for p in planner.encoder.parameters():
        p.requires_grad_(bool(gc["train_encoder"]))

    # environment, policy, collector, loss (the reference is taken now, from the pretrained weights)
    cache = SceneCache(capacity=4)
    env = DenoisingEnv(
        planner,
        train,
        reward,
        num_scenes=int(gc["num_scenes"]),
        group_size=int(gc["group_size"]),
        shared_noise=bool(gc["shared_noise"]),
        cache=cache,
        seed=seed + 1000 * info.rank,  # every rank collects its own scenes and noise
        device=device,
        reward_on=str(gc.get("reward_on", "mean")),
    )
    policy = make_policy(
        planner,
        cache,
        std_floor=float(gc["std_floor"]),
        train_encoder=bool(gc["train_encoder"]),
        spec=env.action_spec,
        amp=amp,
    )
    advantage = GroupRelativeAdvantage(gamma=float(gc["gamma"]), std_floor=float(gc.get("adv_std_floor", 0.0)))
    reg_source = None
    if gc.get("regularizer_data") and int(gc.get("regularizer_scenes", 0)) > 0:
        rds = SceneDataset(gc["regularizer_data"])
        if rds.schema != planner.schema:
            raise ValueError(f"grpo.regularizer_data={gc['regularizer_data']}: scene schema differs from the planner's")
        reg_source = SceneSource(rds.split("train"), torch.Generator().manual_seed(seed + 17 + info.rank))
    loss_fn = DPGRPOLoss(
        policy,
        alpha=float(gc["alpha"]),
        clip_epsilon=gc["clip_epsilon"],
        bc_chains=int(gc["bc_chains"]),
        generator=torch.Generator(device=device).manual_seed(seed + 7 + info.rank),
        regularizer=str(gc.get("regularizer", "bc")),
        regularizer_source=reg_source,
        regularizer_scenes=int(gc.get("regularizer_scenes", 0)) if reg_source is not None else 0,
    )
    params = [p for p in planner.parameters() if p.requires_grad]
    if objective == "ppo":
        pc = cfg["ppo"]
        critic = make_critic(policy).to(device)
        ppo_loss = PPOWithReferenceKL(
            policy,
            critic,
            clip_epsilon=float(pc["clip_epsilon"]),
            kl_coef=float(pc["kl_coef"]),
            gamma=float(gc["gamma"]),
            lmbda=float(pc["lmbda"]),
        )
        params = params + list(critic.parameters())
    opt = make_optimizer(params, lr=float(gc["lr"]))
    logger = make_logger(cfg["logger"], out, "logs") if info.is_main else _NullLogger()
    if info.is_main:
        record_config(out, cfg, force=bool(cfg.get("force_resume", False)))

    # resume
    it, stage, refresh_step = 0, "rl", 0
    before: dict = {}
    state = load_state(out / "ckpt" / "last.pt")
    if state is not None:
        planner.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        env.rng.set_state(state["env_rng"])
        env.source.generator.set_state(state["source_rng"])
        loss_fn.generator.set_state(state["loss_rng"])
        if reg_source is not None and state.get("reg_rng") is not None:
            reg_source.generator.set_state(state["reg_rng"])
        if objective == "ppo" and state.get("critic") is not None:
            critic.load_state_dict(state["critic"])
        it, stage, refresh_step, before = state["iteration"], state["stage"], state["refresh_step"], state["before"]
        if info.is_main:
            truncate_csv_logs(out / "logs", it + refresh_step)
    elif info.is_main:  # evaluations run on rank 0 (the others wait at their first gradient all-reduce)
        before = evaluate(planner, val, reward, cfg)
        logger.log_metrics(before, step=0)
        before.update(evaluate(planner, test, reward, cfg, "test", cfg["eval"]["test_max_scenes"]))

    def checkpoint() -> None:
        if not info.is_main:
            return
        save_state(
            out / "ckpt" / "last.pt",
            {
                "model": planner.state_dict(),
                "optimizer": opt.state_dict(),
                "env_rng": env.rng.get_state(),
                "source_rng": env.source.generator.get_state(),
                "loss_rng": loss_fn.generator.get_state(),
                "reg_rng": reg_source.generator.get_state() if reg_source is not None else None,
                "critic": critic.state_dict() if objective == "ppo" else None,
                "iteration": it,
                "stage": stage,
                "refresh_step": refresh_step,
                "before": before,
            },
        )

    iterations = int(gc["iterations"]) if objective in ("grpo", "ppo") else int(cfg["offline"]["steps"])
    frames = env.batch_size[0] * env.T
    if stage == "rl" and it < iterations and objective in ("dpo", "sl"):
        it = offline_stage(
            cfg,
            objective,
            planner,
            train,
            params,
            opt,
            info,
            logger,
            it,
            iterations,
            seed,
            lambda: (checkpoint(), None)[1],
            lambda: evaluate(planner, val, reward, cfg),
        )
    if stage == "rl" and it < iterations and objective in ("grpo", "ppo"):
        collector = Collector(
            env,
            policy,
            frames_per_batch=frames,
            total_frames=frames * (iterations - it),
            auto_register_policy_transforms=False,
        )
        bar = tqdm(total=iterations, initial=it, desc=objective, disable=not cfg["progress"] or not info.is_main)
        tail_file = out / "train_tail.jsonl"  # the last iterations' diagnostics, for summary.json
        t_collect = time.perf_counter()
        for batch in collector:
            m: dict = {"time/collect": time.perf_counter() - t_collect}
            t0 = time.perf_counter()
            if objective == "grpo":
                advantage(batch)
            else:
                ppo_loss.compute_advantage(batch)
            m["time/advantage"] = time.perf_counter() - t0
            for _ in range(int(gc["epochs"])):
                t0 = time.perf_counter()
                losses = loss_fn(batch) if objective == "grpo" else ppo_loss(batch)
                total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                if objective == "ppo" and it < int(cfg["ppo"].get("critic_warmup", 0)):
                    total = losses["loss_critic"]  # critic warm-up: fit V before the policy follows its advantages
                m["time/loss"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                opt.zero_grad(set_to_none=True)
                total.backward()
                average_gradients(params, info)
                torch.nn.utils.clip_grad_norm_(params, float(gc["grad_clip"]))
                opt.step()
                m["time/backward"] = time.perf_counter() - t0
            it += 1
            m.update({f"train/{k}": v.item() for k, v in losses.items()})
            m["train/reward_mean"] = batch.get(("next", "reward"))[..., -1, 0].mean().item()
            if "reward_group_std" in batch.keys():
                m["train/reward_group_std"] = batch.get("reward_group_std")[..., -1, 0].mean().item()
            if info.is_main and (it % int(cfg["eval"]["every"]) == 0 or it == iterations):
                m.update(evaluate(planner, val, reward, cfg))
            logger.log_metrics(m, step=it)
            if info.is_main:
                with open(tail_file, "a") as f:
                    f.write(json.dumps({"it": it, **{k: v for k, v in m.items() if k.startswith("train/")}}) + "\n")
            bar.update(1)
            bar.set_postfix(reward=f"{m['train/reward_mean']:.3f}", kl=f"{m['train/kl_ref']:.3f}")
            if it % int(cfg["checkpoint"]["every"]) == 0:
                checkpoint()
            t_collect = time.perf_counter()
        collector.shutdown()
        bar.close()
    if stage == "rl":
        stage = "refresh"
        checkpoint()

    # supervised refresh: eps-MSE on the preference scenes (the style train split)
    rc = cfg["refresh"]
    n_refresh = int(rc["steps"]) if objective in ("grpo", "ppo") else 0  # the refresh follows RL only
    if stage == "refresh" and refresh_step < n_refresh:
        ropt = make_optimizer(params, lr=float(rc["lr"]))
        g = torch.Generator(device=device).manual_seed(seed + 11 + refresh_step)
        bs = min(int(rc["batch_size"]), train.batch_size[0])
        bs -= bs % info.world_size
        order = [b for e in range(n_refresh) for b in epoch_batches(train.batch_size[0], bs, seed, e)]
        for step in range(refresh_step, n_refresh):
            planner.train()
            with autocast(device, amp):
                loss = planner.eps_loss(train[shard_batch(order[step], info)].to(device), generator=g).mean()
            ropt.zero_grad(set_to_none=True)
            loss.backward()
            average_gradients(params, info)
            ropt.step()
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
            "objective": objective,
            "reward": cfg["reward"],
            "data": str(cfg["data"]),
        },
    )
    summary = {
        "objective": objective,
        "before": before,
        "after": after,
        "iterations": iterations,
        "refresh_steps": n_refresh,
        "train_final": train_tail(out / "train_tail.jsonl", iterations),
    }
    (out / "summary.json").write_text(jsonio.dumps(summary, indent=2))
    cleanup(info)
    return summary


if __name__ == "__main__":
    from trajhf_rl.training.recipes import run_script, show_result

    run_script(main, show_result)
