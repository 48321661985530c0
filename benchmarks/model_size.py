"""Parameters, memory and FLOPs per training step of the planner at a given scale.

    python benchmarks/model_size.py [--config recipes/pretrain/paper_scale.yaml] [--json FILE]
    python benchmarks/model_size.py --overrides recipes/pretrain/paper_scale.yaml   # prints key=value overrides

FLOPs come from ``torch.utils.flop_counter`` on a forward + backward of the eps-MSE loss at a
small batch, scaled linearly to the configured batch; activation memory is the bytes autograd
saves for the backward pass at that batch, scaled the same way; optimiser memory is weights,
gradients and Adam's two moments in float32 (16 bytes per parameter).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
import yaml
from torch.utils.flop_counter import FlopCounterMode

from trajhf_rl.data.schema import RasterConfig, SceneSchema, empty_scenes
from trajhf_rl.diffusion.actions import ActionNormalizer
from trajhf_rl.modules.denoiser import DenoiserConfig
from trajhf_rl.modules.encoders import EncoderConfig
from trajhf_rl.modules.planner import DiffusionPlanner, PlannerConfig


def build(cfg: dict) -> tuple[DiffusionPlanner, SceneSchema, int]:
    r = cfg.get("raster", {})
    schema = SceneSchema(
        raster=RasterConfig(rows=r.get("rows", 80), cols=r.get("cols", 32), resolution=r.get("resolution", 1.25))
    )
    m = cfg.get("model", {})
    dim = m.get("dim", 64)
    enc = EncoderConfig(dim=dim, bev_channels=tuple(cfg.get("bev_channels", (16, 32, 64))), mlp_hidden=max(64, dim))
    den = DenoiserConfig(dim=dim, depth=m.get("depth", 3), heads=m.get("heads", 4))
    planner = DiffusionPlanner(
        PlannerConfig(encoder=enc, denoiser=den, T=m.get("T", 10)),
        schema,
        ActionNormalizer(torch.zeros(8, 2), torch.ones(8, 2)),
    )
    return planner, schema, int(cfg.get("train", {}).get("batch_size", 64))


def measure(planner: DiffusionPlanner, schema: SceneSchema, batch: int, probe: int = 2) -> dict:
    scenes = empty_scenes(probe, schema)
    saved = [0]

    def pack(t):
        saved[0] += t.numel() * t.element_size()
        return t

    with FlopCounterMode(display=False) as fc, torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = planner.eps_loss(scenes, generator=torch.Generator().manual_seed(0)).mean()
        loss.backward()
    flops = fc.get_total_flops() / probe * batch
    params = planner.num_parameters()
    enc = sum(p.numel() for p in planner.encoder.parameters())
    return {
        "parameters": params,
        "encoder_parameters": enc,
        "denoiser_parameters": params - enc,
        "batch": batch,
        "train_flops_per_step": flops,
        "activation_bytes_per_step": saved[0] / probe * batch,
        "optimizer_state_bytes": 16 * params,
        "sampling_flops_per_plan_K1": fc.get_total_flops() / probe / 3 * planner.T / 1.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--config", default=None, help="a YAML like recipes/pretrain/paper_scale.yaml (default: the CPU defaults)"
    )
    ap.add_argument("--overrides", default=None, help="print the pretrain recipe overrides of a scale file and exit")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.overrides:
        cfg = yaml.safe_load(Path(args.overrides).read_text())
        model = dict(cfg.get("model", {}), bev_channels=str(cfg.get("bev_channels", [16, 32, 64])).replace(" ", ""))
        out = [f"model.{k}={v}" for k, v in model.items()] + [f"train.{k}={v}" for k, v in cfg.get("train", {}).items()]
        print(" ".join(out))
        return
    torch.set_num_threads(2)
    cfg = yaml.safe_load(Path(args.config).read_text()) if args.config else {}
    planner, schema, batch = build(cfg)
    res = measure(planner, schema, batch)
    gb = 1024**3
    print(
        f"parameters: {res['parameters'] / 1e6:.2f} M (encoders {res['encoder_parameters'] / 1e6:.2f} M, "
        f"denoiser {res['denoiser_parameters'] / 1e6:.2f} M)"
    )
    print(f"training step at batch {batch}: {res['train_flops_per_step'] / 1e9:.1f} GFLOP (forward + backward)")
    print(
        f"memory: weights + grads + Adam {res['optimizer_state_bytes'] / gb:.2f} GiB, "
        f"activations saved for backward {res['activation_bytes_per_step'] / gb:.2f} GiB (float32)"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
