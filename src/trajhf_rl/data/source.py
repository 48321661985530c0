"""Scene sources: where an environment (or a regulariser) draws its scenes from."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from trajhf_rl.keys import SCENE, STYLE_WEIGHT_KEY, NestedKey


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


class MixedSceneSource(SceneSource):
    """Draws B scenes per reset: ``round(share * B)`` from ``extra``, the rest from ``primary``.

    The RL batch beyond the preference scenes: ``primary`` is D_p (the scenes the style reward is
    fitted for), ``extra`` any other scenes of the same schema (normal driving, states a planner
    reached in closed loop). Every scene carries ``weight_key`` (float32 []): 1.0 for a primary
    scene, 0.0 for an extra one, which :class:`trajhf_rl.envs.rewards.SceneWeightedReward` reads to
    apply the style reward only where it was fitted (the safety terms apply everywhere). Ids are
    the primary's row indices and ``len(primary) + row`` for the extra scenes, so they stay unique.
    A batch holds the keys both sources have (D_p's own fields, such as its counterfactual future,
    are left out); the extra scenes must have every scene key (``trajhf_rl.keys.SCENE``) the
    primary ones have.

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> src = MixedSceneSource(empty_scenes(10), empty_scenes(5), share=0.25,
        ...                        generator=torch.Generator().manual_seed(0))
        >>> scenes, ids = src(8)
        >>> scenes["style_weight"].tolist()
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]
        >>> bool((ids[6:] >= 10).all())
        True
    """

    def __init__(
        self,
        primary: TensorDictBase,
        extra: TensorDictBase,
        share: float,
        generator: torch.Generator | None = None,
        *,
        weight_key: NestedKey = STYLE_WEIGHT_KEY,
    ):
        if not 0.0 <= float(share) <= 1.0:
            raise ValueError(f"extra share must be in [0, 1], got {share}")
        pk, ek = set(primary.keys(True, True)), set(extra.keys(True, True))
        required = {k for k in (getattr(SCENE, f) for f in SCENE.__dataclass_fields__) if k in pk}
        missing = sorted(map(str, required - ek))
        if missing:
            raise ValueError(f"the extra scenes lack scene keys the primary scenes have: {', '.join(missing[:6])}")
        super().__init__(primary, generator)
        self.extra, self.share, self.weight_key = extra, float(share), weight_key
        # the keys both sources hold: D_p's own fields (e.g. its counterfactual future) stay out of a mixed batch
        self.keys = sorted(pk & ek, key=str)

    @property
    def store(self) -> TensorDictBase | None:
        return None  # two stores: ids are not rows of one TensorDict

    def counts(self, b: int) -> tuple[int, int]:
        """(primary, extra) scenes in a batch of ``b``."""
        ne = int(round(self.share * b))
        return b - ne, ne

    def __call__(self, b: int) -> tuple[TensorDict, torch.Tensor]:
        npri, nex = self.counts(b)
        n_p, n_e = self.source.batch_size[0], self.extra.batch_size[0]
        if npri > n_p or nex > n_e:
            raise ValueError(
                f"asked for {npri} primary and {nex} extra distinct scenes per batch from sources of {n_p} and {n_e}"
            )
        ip = torch.randperm(n_p, generator=self.generator)[:npri]
        ie = torch.randperm(n_e, generator=self.generator)[:nex]
        parts = []
        for td, idx, w in ((self.source, ip, 1.0), (self.extra, ie, 0.0)):
            part = td[idx].select(*self.keys).clone()
            part.set(self.weight_key, torch.full((len(idx),), w, dtype=torch.float32))
            parts.append(part)
        return torch.cat(parts), torch.cat([ip, n_p + ie])
