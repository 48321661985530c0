"""A cache of the scenes (and their encoded conditions) that a DenoisingEnv is rolling out.

The environment encodes each scene once at reset and stores the scene and its conditions here
under a unique id (``scene_uid``). The observation carries only that id, so conditions are
never copied B*K*T times: the policy looks them up per *unique* scene, and the loss re-reads
the scenes to re-encode each unique scene once with gradients when the encoders are trained.
The cache keeps the last ``capacity`` scene batches.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from tensordict import TensorDict


class SceneCache:
    """Scenes and conditions by ``scene_uid``.

    Example:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> cache = SceneCache(capacity=2)
        >>> uids = cache.add(empty_scenes(3), TensorDict({"ego": torch.zeros(3, 4)}, [3]))
        >>> uids.tolist()
        [0, 1, 2]
        >>> cache.scenes(torch.tensor([2, 0])).batch_size
        torch.Size([2])
    """

    def __init__(self, capacity: int = 4):
        self.capacity = capacity
        self._batches: OrderedDict[int, tuple[int, TensorDict, TensorDict | None]] = OrderedDict()
        self._next = 0

    def add(self, scenes: TensorDict, cond: TensorDict | None) -> torch.Tensor:
        """Store a batch [B]; return its uids [B]."""
        b = scenes.batch_size[0]
        start = self._next
        self._batches[start] = (b, scenes, cond)
        self._next += b
        while len(self._batches) > self.capacity:
            self._batches.popitem(last=False)
        return torch.arange(start, start + b)

    def _locate(self, uids: torch.Tensor) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
        out = []
        found = torch.zeros(uids.shape, dtype=torch.bool)
        for start, (b, _, _) in self._batches.items():
            sel = (uids >= start) & (uids < start + b)
            if sel.any():
                out.append((start, sel.nonzero().flatten(), uids[sel] - start))
                found |= sel
        if not found.all():
            missing = uids[~found][:5].tolist()
            raise KeyError(f"scene uids {missing} are no longer in the cache (capacity {self.capacity} batches)")
        return out

    def _gather(self, uids: torch.Tensor, which: int) -> TensorDict:
        parts = self._locate(uids)
        if len(parts) == 1 and len(parts[0][1]) == len(uids):
            start, _, rows = parts[0]
            return self._batches[start][which][rows]
        pieces, order = [], []
        for start, pos, rows in parts:
            pieces.append(self._batches[start][which][rows])
            order.append(pos)
        td = torch.cat(pieces)
        inv = torch.empty_like(torch.cat(order))
        inv[torch.cat(order)] = torch.arange(len(inv))
        return td[inv]

    def scenes(self, uids: torch.Tensor) -> TensorDict:
        """Scene rows for ``uids`` (in the given order)."""
        return self._gather(uids, 1)

    def conditions(self, uids: torch.Tensor) -> TensorDict:
        """Encoded conditions for ``uids`` (in the given order)."""
        return self._gather(uids, 2)

    def __len__(self) -> int:
        return sum(b for b, _, _ in self._batches.values())
