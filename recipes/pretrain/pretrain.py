"""Pretrain a planner (DDPM in action space, or the regression baseline) on a scene dataset.

    python recipes/pretrain/pretrain.py [key=value ...]      (defaults: recipes/pretrain/config.yaml)

Reads top to bottom: config -> data -> normaliser -> model -> optimiser -> logger -> resume ->
loop (train step, periodic validation, periodic checkpoint) -> export ``out/model``.
A run that is killed resumes from ``out/ckpt/last.pt`` when started again with the same
command and finishes with the same result as an uninterrupted run.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from trajhf_rl.data.dataset import SceneDataset
from trajhf_rl.diffusion.actions import ActionNormalizer, trajectory_to_actions
from trajhf_rl.evaluation.planner_eval import evaluate_planner
from trajhf_rl.keys import SCENE
from trajhf_rl.modules.denoiser import DenoiserConfig
from trajhf_rl.modules.encoders import EncoderConfig
from trajhf_rl.modules.planner import PlannerConfig, make_planner
from trajhf_rl.training.config import load_config
from trajhf_rl.training.state import (
    epoch_batches,
    load_state,
    make_logger,
    save_state,
    seed_everything,
    truncate_csv_logs,
)

DEFAULT_CONFIG = Path(__file__).with_name("config.yaml")


def planner_config(m: dict) -> PlannerConfig:
    return PlannerConfig(
        head=m["head"],
        encoder=EncoderConfig(dim=m["dim"], use_bev=m["use_bev"], use_agents=m["use_agents"], use_lanes=m["use_lanes"]),
        denoiser=DenoiserConfig(dim=m["dim"], depth=m["depth"], heads=m["heads"]),
        T=m["T"],
        schedule=m["schedule"],
        variance=m["variance"],
        clip_x0=m["clip_x0"],
    )


def main(argv: list[str] | None = None) -> dict:
    cfg = load_config(DEFAULT_CONFIG, sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(int(cfg["train"]["num_threads"]))
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    gen = seed_everything(int(cfg["seed"]))

    # data and normaliser (fitted on the training split only)
    ds = SceneDataset(cfg["data"])
    train = ds.split("train")
    val = ds.split("val")
    normalizer = ActionNormalizer.fit(trajectory_to_actions(train.get(SCENE.future).clone()))

    # model, optimiser, schedule
    planner = make_planner(planner_config(cfg["model"]), ds.schema, normalizer)
    tc = cfg["train"]
    steps = int(tc["steps"])
    opt = torch.optim.AdamW(planner.parameters(), lr=tc["lr"], weight_decay=tc["weight_decay"])
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tc["lr"], total_steps=steps, pct_start=0.1)
    logger = make_logger(cfg["logger"], out, "logs")
    (out / "config.resolved.json").write_text(json.dumps(cfg, indent=2))

    # resume
    step, epoch, batch_in_epoch = 0, 0, 0
    state = load_state(out / "ckpt" / "last.pt")
    if state is not None:
        planner.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        step, epoch, batch_in_epoch = state["step"], state["epoch"], state["batch_in_epoch"]
        truncate_csv_logs(out / "logs", step)

    def checkpoint() -> None:
        save_state(
            out / "ckpt" / "last.pt",
            {
                "model": planner.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "generator": gen.get_state(),
                "step": step,
                "epoch": epoch,
                "batch_in_epoch": batch_in_epoch,
            },
        )

    n_train = train.batch_size[0]
    bs = min(int(tc["batch_size"]), n_train)
    bar = tqdm(total=steps, initial=step, desc=f"pretrain {cfg['model']['head']}", disable=not cfg["progress"])
    t_start, seen = time.perf_counter(), 0
    last_eval: dict = {}
    while step < steps:
        batches = epoch_batches(n_train, bs, int(cfg["seed"]), epoch)
        while batch_in_epoch < len(batches) and step < steps:
            planner.train()
            batch = train[batches[batch_in_epoch]]
            if cfg["model"]["head"] == "diffusion":
                loss = planner.eps_loss(batch, generator=gen).mean()
            else:
                loss = planner.regression_loss(batch).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(planner.parameters(), tc["grad_clip"])
            opt.step()
            sched.step()
            step += 1
            batch_in_epoch += 1
            seen += bs
            metrics = {"train/loss": loss.item(), "train/grad_norm": gnorm.item(), "train/lr": sched.get_last_lr()[0]}
            if step % int(cfg["eval"]["every"]) == 0 or step == steps:
                res = evaluate_planner(
                    planner,
                    (val[i : i + 64] for i in range(0, val.batch_size[0], 64)),
                    k=int(cfg["eval"]["k"]),
                    seed=0,
                    with_diversity=False,
                    max_scenes=int(cfg["eval"]["max_scenes"]),
                )
                last_eval = {f"eval/{k}": v for k, v in res.items() if k != "scenes"}
                metrics.update(last_eval)
            metrics["time/samples_per_s"] = seen / (time.perf_counter() - t_start)
            logger.log_metrics(metrics, step=step)
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % int(cfg["checkpoint"]["every"]) == 0:
                checkpoint()
        if batch_in_epoch >= len(batches):
            epoch, batch_in_epoch = epoch + 1, 0
    bar.close()
    checkpoint()
    planner.save_pretrained(out / "model", extra={"trained_on": str(cfg["data"]), "steps": steps})
    summary = {
        "steps": steps,
        "parameters": planner.num_parameters(),
        **last_eval,
        "train_samples_per_s": seen / max(time.perf_counter() - t_start, 1e-9),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
