"""Resume state (written atomically), seeding, loggers, and the deterministic batch order."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch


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
