"""Resume state (written atomically), seeding, loggers, and the deterministic batch order."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch


def unique_parameters(params) -> list[torch.nn.Parameter]:
    """``params`` as a list, refusing a parameter that appears twice (it would take two optimiser steps).

    Example:
        >>> lin = torch.nn.Linear(2, 2)
        >>> len(unique_parameters(lin.parameters()))
        2
        >>> unique_parameters([lin.weight, lin.weight])
        Traceback (most recent call last):
        ...
        ValueError: 1 parameter(s) appear more than once among the parameters given to the optimiser (shapes [(2, 2)])
    """
    out, seen, dup = [], set(), []
    for p in params:
        if id(p) in seen:
            dup.append(tuple(p.shape))
            continue
        seen.add(id(p))
        out.append(p)
    if dup:
        raise ValueError(
            f"{len(dup)} parameter(s) appear more than once among the parameters given to the optimiser (shapes {dup})"
        )
    return out


def make_optimizer(params, lr: float, kind: str = "adam") -> torch.optim.Optimizer:
    """Adam (or AdamW) over ``params``, each exactly once (see :func:`unique_parameters`)."""
    params = unique_parameters(params)
    if kind == "adam":
        return torch.optim.Adam(params, lr=lr)
    if kind == "adamw":
        return torch.optim.AdamW(params, lr=lr)
    raise ValueError(f"optimiser kind must be 'adam' or 'adamw', got {kind!r}")


def seed_everything(seed: int) -> torch.Generator:
    """Seed python, numpy and torch; return a torch Generator seeded with ``seed``."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def save_state(path: str | Path, state: dict) -> None:
    """torch.save to a temporary file, then rename: a crash never leaves a torn checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_state(path: str | Path) -> dict | None:
    path = Path(path)
    if not path.is_file():
        return None
    return torch.load(path, map_location="cpu", weights_only=False)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, drop_last: bool = True) -> list[torch.Tensor]:
    """The batches of one epoch: a permutation seeded by (seed, epoch), so a resumed run sees the same order."""
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    perm = torch.randperm(n, generator=g)
    stop = (n // batch_size) * batch_size if drop_last and n >= batch_size else n
    return [perm[i : i + batch_size] for i in range(0, stop, batch_size)]


def make_logger(kind: str, log_dir: str | Path, name: str = "logs"):
    """A TorchRL logger: ``csv`` (default) or ``tensorboard``."""
    from torchrl.record.loggers import get_logger

    if kind not in ("csv", "tensorboard"):
        raise ValueError(f"logger must be 'csv' or 'tensorboard', got {kind!r}")
    return get_logger(kind, logger_name=str(log_dir), experiment_name=name)


def truncate_csv_logs(log_dir: str | Path, after_step: int) -> None:
    """Drop CSV rows logged after ``after_step`` (a resumed run re-logs them)."""
    for f in Path(log_dir).rglob("*.csv"):
        lines = f.read_text().splitlines()
        keep = [ln for ln in lines if ln and int(float(ln.split(",")[0])) <= after_step]
        f.write_text("".join(k + "\n" for k in keep))
