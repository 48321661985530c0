"""Scene sources: where an environment (or a regulariser) draws its scenes from."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase


class SceneSource:
    """Draws B scenes per reset from a scene TensorDict (e.g. a memmap split) or a replay buffer.

    From a TensorDict the B scenes are distinct rows (drawn without replacement) and their row
    indices are returned as ids, so every process can find them again in the same store.
    """

    def __init__(self, source, generator: torch.Generator | None = None):
        self.source = source
        self.generator = generator or torch.Generator().manual_seed(0)

    @property
    def store(self) -> TensorDictBase | None:
        return self.source if isinstance(self.source, TensorDictBase) else None

    def __call__(self, b: int) -> tuple[TensorDict, torch.Tensor | None]:
        if isinstance(self.source, TensorDictBase):
            n = self.source.batch_size[0]
            if b > n:
                raise ValueError(f"asked for {b} distinct scenes per batch from a source of {n}")
            idx = torch.randperm(n, generator=self.generator)[:b]
            return self.source[idx].clone(), idx
        if hasattr(self.source, "sample"):
            return self.source.sample(b).clone(), None
        if callable(self.source):
            return self.source(b), None
        raise TypeError(f"scene source must be a TensorDict, a replay buffer or a callable, got {type(self.source)}")
