"""Checkpoint folders shared by every model: ``model.safetensors`` + ``config.json``, written
atomically per file, read back with the schema version checked."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from trajhf_rl.data.schema import SCHEMA_VERSION
from trajhf_rl.jsonio import read_json


class CheckpointError(ValueError):
    """A checkpoint folder is missing, of another schema version, or inconsistent."""


def save_checkpoint(path: str | Path, state_dict: dict[str, torch.Tensor], config: dict) -> Path:
    """Write the weights and ``config`` (plus the scene schema version) into the folder ``path``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / "model.safetensors.tmp"
    save_file({k: v.contiguous() for k, v in state_dict.items()}, str(tmp))
    tmp.replace(path / "model.safetensors")
    cfg = {"schema_version": SCHEMA_VERSION, **config}
    (path / "config.json.tmp").write_text(json.dumps(cfg, indent=2))
    (path / "config.json.tmp").replace(path / "config.json")
    return path


def read_checkpoint(path: str | Path, kind: str, expected_model: str | None = None) -> tuple[dict, dict]:
    """The config and weights of a checkpoint folder; errors name the file and what was wrong."""
    path = Path(path)
    cfg_file, weights = path / "config.json", path / "model.safetensors"
    if not cfg_file.is_file() or not weights.is_file():
        raise CheckpointError(f"{path}: not a {kind} checkpoint (needs config.json and model.safetensors)")
    cfg = read_json(cfg_file, CheckpointError)
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{cfg_file}: expected a JSON object, got {type(cfg).__name__}")
    held = cfg.get("trajhf_rl_model")
    if expected_model is not None and held != expected_model:
        raise CheckpointError(f"{cfg_file}: holds a {held or 'model of unknown kind'}, not a {expected_model}")
    if expected_model is None and held == "RewardModel":
        raise CheckpointError(f"{path}: this is a reward-model checkpoint, not a {kind} checkpoint")
    if cfg.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(
            f"{cfg_file}: checkpoint for scene schema version {cfg.get('schema_version')}, this trajhf-rl uses "
            f"{SCHEMA_VERSION}; retrain or convert it"
        )
    try:
        state = load_file(str(weights))
    except Exception as e:  # safetensors raises its own error types for truncated, empty or random files
        raise CheckpointError(f"{weights}: not a readable safetensors file ({type(e).__name__}: {e})") from None
    return cfg, state


def load_weights(model: torch.nn.Module, state: dict[str, torch.Tensor], weights: Path) -> None:
    """``model.load_state_dict(state)``, with missing, unexpected and wrongly-shaped tensors named."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [
        f"{k} {tuple(state[k].shape)} (expected {tuple(own[k].shape)})"
        for k in own
        if k in state and state[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        raise CheckpointError(
            f"{weights}: weights do not fit the config (missing {missing[:3]}, unexpected {unexpected[:3]}, "
            f"wrong shape {shapes[:3]})"
        )
    model.load_state_dict(state)
