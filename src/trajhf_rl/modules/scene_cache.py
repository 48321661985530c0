"""A cache of the scenes (and their encoded conditions) that a DenoisingEnv is rolling out.

The environment encodes each scene once at reset and stores the scene and its conditions here
under an id (``scene_uid``). The observation carries only that id, so conditions are never
copied B*K*T times: the policy looks them up per *unique* scene, and the loss re-reads the
scenes to re-encode each unique scene once with gradients when the encoders are trained.

With a ``store`` (the scene split the env samples from, e.g. a memmap TensorDict) the uid is
the row index in that store, so any process can recover a scene that its own cache has never
seen: this is what lets TorchRL's multi-process collectors run the env and the policy in
workers while the loss runs in the main process. The cache keeps the last ``capacity``
batches, plus one batch per named ``slot`` (e.g. the regulariser's extra scenes), which only the
next batch added to the same slot replaces.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from tensordict import TensorDict, TensorDictBase


class SceneCache:
    """Scenes and conditions by ``scene_uid``.

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> cache = SceneCache(capacity=2)
        >>> uids = cache.add(empty_scenes(3), TensorDict({"ego": torch.zeros(3, 4)}, [3]))
        >>> uids.tolist()
        [0, 1, 2]
        >>> cache.scenes(torch.tensor([2, 0])).batch_size
        torch.Size([2])
    """

    def __init__(self, capacity: int = 4, store: TensorDictBase | None = None):
        self.capacity = capacity
        self.store = store
        self._batches: OrderedDict[int, tuple[torch.Tensor, TensorDict, TensorDict | None]] = OrderedDict()
        self._index: dict[int, tuple[int, int]] = {}
        self._next_key = 0
        self._next_uid = 0
        self._slots: dict[str, int] = {}

    def _drop(self, key: int) -> None:
        ou = self._batches.pop(key)[0]
        for u in ou.tolist():
            if self._index.get(u, (None,))[0] == key:
                del self._index[u]

    def add(
        self,
        scenes: TensorDict,
        cond: TensorDict | None,
        uids: torch.Tensor | None = None,
        *,
        slot: str | None = None,
    ) -> torch.Tensor:
        """Store a batch [B] under ``uids`` (default: fresh running ids); return the uids.

        With ``slot``, the batch replaces the slot's previous batch and is never evicted by capacity."""
        b = scenes.batch_size[0]
        if uids is None:
            uids = torch.arange(self._next_uid, self._next_uid + b)
            self._next_uid += b
        key = self._next_key
        self._next_key += 1
        if slot is not None and slot in self._slots:
            self._drop(self._slots[slot])
        self._batches[key] = (uids, scenes, cond)
        for row, u in enumerate(uids.tolist()):
            self._index[u] = (key, row)
        if slot is not None:
            self._slots[slot] = key
        pinned = set(self._slots.values())
        while len(self._batches) - len(pinned) > self.capacity:
            self._drop(next(k for k in self._batches if k not in pinned))
        return uids

    def put_conditions(self, uids: torch.Tensor, cond: TensorDict) -> None:
        """Cache conditions computed elsewhere (e.g. by a policy in a worker process)."""
        self.add(self.scenes(uids), cond, uids)

    def _gather(self, uids: torch.Tensor, which: int) -> TensorDict | None:
        uids = uids.cpu()  # ids may arrive on the env's device; the index and the store are on the CPU
        locs = [self._index.get(u) for u in uids.tolist()]
        if any(loc is None for loc in locs):
            if which == 2:
                return None
            if self.store is None:
                missing = [u for u, loc in zip(uids.tolist(), locs, strict=True) if loc is None][:5]
                raise KeyError(f"scene uids {missing} are no longer in the cache (capacity {self.capacity} batches)")
            return self.store[uids].clone()  # uids are row indices of the store
        keys = {loc[0] for loc in locs}
        if len(keys) == 1:
            src = self._batches[keys.pop()][which]
            return None if src is None else src[torch.tensor([loc[1] for loc in locs], device=src.device)]
        pieces = []
        for k, row in locs:
            src = self._batches[k][which]
            if src is None:
                return None
            pieces.append(src[row])
        return torch.stack(pieces)

    def scenes(self, uids: torch.Tensor) -> TensorDict:
        """Scene rows for ``uids`` (in the given order)."""
        return self._gather(uids, 1)

    def conditions(self, uids: torch.Tensor) -> TensorDict | None:
        """Encoded conditions for ``uids`` (in the given order), or None if any is not cached."""
        return self._gather(uids, 2)

    def clear(self) -> None:
        """Forget every batch (e.g. after the encoder weights changed)."""
        self._batches.clear()
        self._index.clear()
        self._slots.clear()

    def __len__(self) -> int:
        return len(self._index)
