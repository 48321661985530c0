"""Datasets on disk: tensordict memmap storage per split plus a JSON card.

Layout of a dataset folder::

    DIR/card.json            source, style(s), suite, counts, seeds, schema, statistics
    DIR/{train,val,test}/    one memory-mapped TensorDict per split

A dataset is written into a sibling temporary folder and renamed into place only when complete
(the card is the last file written), so an interrupted run never leaves a folder that looks
like a dataset. Splits are by recording (a simulated episode or a recorded car).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from trajhf_rl.data.schema import SCHEMA_VERSION, SceneSchema, validate
from trajhf_rl.jsonio import read_json
from trajhf_rl.keys import PREF, SCENE

SPLITS = ("train", "val", "test")
CARD = "card.json"


class DatasetError(ValueError):
    """A dataset folder is missing, incomplete, or of another schema version."""


def counterfactual_scenes(scenes: TensorDict, where: str = "scenes") -> TensorDict:
    """The same scenes with the normal counterfactual as their future: in the switch setting, a style
    split's normal history followed by what the normal profile does from the fork (``pref.counterfactual_future``)
    instead of the styled continuation. The normal-driving check on exactly the style split's scenes.

    Examples:
        >>> cf = {"counterfactual_future": torch.zeros(2, 8, 3)}
        >>> td = TensorDict({"future": torch.ones(2, 8, 3), "pref": cf}, [2])
        >>> counterfactual_scenes(td).get("future").sum().item(), td.get("future").sum().item()
        (0.0, 48.0)
    """
    if PREF.counterfactual not in scenes.keys(include_nested=True):
        raise DatasetError(
            f"{where}: no field {'.'.join(PREF.counterfactual)} (generate the style split with a normal "
            "counterfactual, as the pipeline's switch setting does)"
        )
    cf = scenes.get(PREF.counterfactual)
    if cf.shape != scenes.get(SCENE.future).shape:
        raise DatasetError(
            f"{where}: {'.'.join(PREF.counterfactual)} has shape {tuple(cf.shape)}, expected the future's "
            f"{tuple(scenes.get(SCENE.future).shape)}"
        )
    out = scenes.clone(False)  # a shallow copy: the original keeps its future
    out.set(SCENE.future, cf)
    return out


def stack_scenes(scenes: list[dict], schema: SceneSchema) -> TensorDict:
    """Stack per-scene numpy dicts (keyed by schema key) into one batched TensorDict."""
    td = TensorDict({}, batch_size=[len(scenes)])
    dtypes = schema.dtypes()
    for key in schema.shapes():
        if key == SCENE.scene_id:
            continue
        arr = np.stack([np.asarray(s[key]) for s in scenes]) if scenes else np.zeros((0, *schema.shapes()[key]))
        td.set(key, torch.as_tensor(arr).to(dtypes[key]))
    td.set(SCENE.scene_id, torch.arange(len(scenes), dtype=torch.int64))
    if scenes:  # optional extra keys (e.g. counterfactual futures) present in every scene
        extra = set(scenes[0]) - set(schema.shapes())
        for key in sorted(extra, key=str):
            if all(key in s for s in scenes):
                td.set(key, torch.as_tensor(np.stack([np.asarray(s[key]) for s in scenes])))
    return td


def split_by_recording(
    recording_ids: torch.Tensor, fractions=(0.8, 0.1, 0.1), seed: int = 0
) -> dict[str, torch.Tensor]:
    """Indices of each split; every recording lands in exactly one split.

    Examples:
        >>> ids = torch.tensor([0, 0, 1, 1, 2, 3, 4, 5, 6, 7, 8, 9])
        >>> s = split_by_recording(ids)
        >>> sum(len(v) for v in s.values())
        12
    """
    uniq = torch.unique(recording_ids)
    g = torch.Generator().manual_seed(seed)
    perm = uniq[torch.randperm(len(uniq), generator=g)]
    n = len(uniq)
    n_train = int(round(fractions[0] * n))
    n_val = int(round(fractions[1] * n))
    if n >= 3:
        n_train = min(max(n_train, 1), n - 2)
        n_val = max(n_val, 1)
    groups = {"train": perm[:n_train], "val": perm[n_train : n_train + n_val], "test": perm[n_train + n_val :]}
    return {k: torch.nonzero(torch.isin(recording_ids, v)).flatten() for k, v in groups.items()}


def _float_stats(td: TensorDict) -> dict:
    from trajhf_rl.data.style_stats import style_statistics, summarize

    stats: dict = {}
    if td.batch_size[0] == 0:
        return stats
    speed = td.get(SCENE.ego_state)[:, 0]
    fut = td.get(SCENE.future)
    stats["ego_speed"] = {
        "mean": speed.mean().item(),
        "std": speed.std().item(),
        "min": speed.min().item(),
        "max": speed.max().item(),
    }
    stats["future_final_x"] = {"mean": fut[:, -1, 0].mean().item(), "std": fut[:, -1, 0].std().item()}
    stats["future_final_y"] = {"mean": fut[:, -1, 1].mean().item(), "std": fut[:, -1, 1].std().item()}
    stats["agents_per_scene"] = td.get(SCENE.agents_mask).sum(-1).float().mean().item()
    stats["lanes_per_scene"] = td.get(SCENE.lanes_mask).any(-1).sum(-1).float().mean().item()
    stats["style"] = summarize(style_statistics(td))
    return stats


def write_dataset(
    out: str | Path,
    scenes: TensorDict,
    *,
    schema: SceneSchema,
    meta: dict,
    split_seed: int = 0,
    fractions=(0.8, 0.1, 0.1),
    overwrite: bool = False,
    splits: dict[str, torch.Tensor] | None = None,
) -> dict:
    """Validate, split and write ``scenes`` to ``out`` atomically; return the card.

    ``splits``: the scenes' indices of each of train/val/test as given (e.g. a subset that keeps its
    source's splits), instead of drawing them by recording with ``split_seed`` and ``fractions``; every
    scene in exactly one."""
    out = Path(out)
    check_output_dir(out, overwrite=overwrite)
    validate(scenes, schema, where=str(out))
    if splits is None:
        splits = split_by_recording(scenes.get(SCENE.recording_id), fractions, seed=split_seed)
    else:
        if set(splits) != set(SPLITS):
            raise ValueError(f"{out}: splits must name exactly {list(SPLITS)}, got {sorted(splits)}")
        every = torch.cat([torch.as_tensor(splits[n], dtype=torch.long) for n in SPLITS])
        if every.numel() != scenes.batch_size[0] or not torch.equal(every.sort().values, torch.arange(every.numel())):
            raise ValueError(f"{out}: splits must hold every one of the {scenes.batch_size[0]} scenes exactly once")
        splits = {n: torch.as_tensor(splits[n], dtype=torch.long) for n in SPLITS}
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        for name in SPLITS:
            part = scenes[splits[name]]
            part.memmap_(tmp / name)
        card = {
            **meta,  # the computed fields below win: a meta copied from another card must not relabel this one
            "schema_version": SCHEMA_VERSION,
            "schema": schema.to_dict(),
            "num_scenes": int(scenes.batch_size[0]),
            "num_recordings": int(torch.unique(scenes.get(SCENE.recording_id)).numel()),
            "splits": {n: int(len(splits[n])) for n in SPLITS},
            "split_seed": split_seed,
            "split_fractions": list(fractions),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "statistics": _float_stats(scenes),
        }
        (tmp / CARD).write_text(json.dumps(card, indent=2))
        if out.exists():
            shutil.rmtree(out) if overwrite else out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return card


def _remove_stale_tmp(out: Path) -> None:
    """Remove ``.NAME.tmp-PID`` folders left beside ``out`` by a write whose process is gone."""
    parent = out.parent
    if not parent.is_dir():
        return
    for tmp in parent.glob(f".{out.name}.tmp-*"):
        pid = tmp.name.rsplit("-", 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)  # still running: leave it
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except PermissionError:
            pass


def check_output_dir(out: Path, *, overwrite: bool = False) -> None:
    """Refuse an output folder that holds another dataset or other files (unless ``overwrite``), and an
    output path that is a file. Stale ``.NAME.tmp-PID`` siblings of interrupted writes are removed."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: is a file, not a folder; choose a folder for the dataset")
    _remove_stale_tmp(out)
    if not out.exists() or overwrite:
        if overwrite and out.exists() and not (out / CARD).exists() and any(out.iterdir()):
            raise DatasetError(f"{out}: holds files that are not a dataset; refusing to overwrite")
        return
    if (out / CARD).exists():
        raise DatasetError(f"{out}: already holds a dataset (pass --overwrite to replace it)")
    if any(out.iterdir()):
        raise DatasetError(f"{out}: folder is not empty")


_DTYPE_BYTES = {
    "torch.float32": 4,
    "torch.float64": 8,
    "torch.float16": 2,
    "torch.bfloat16": 2,
    "torch.int64": 8,
    "torch.int32": 4,
    "torch.int16": 2,
    "torch.int8": 1,
    "torch.uint8": 1,
    "torch.bool": 1,
}


def check_finite(td: TensorDict, folder: Path, chunk_elements: int = 1 << 22) -> None:
    """Every floating-point value of a split is finite: a NaN or infinity in a scene file would train a
    planner into NaN weights without an error. Read in chunks (a few MB at a time); the error names the
    file, the first bad scene and how many values are bad.

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> td = empty_scenes(3)
        >>> td["future"][1, 0, 0] = float("nan")
        >>> check_finite(td, Path("ds/train"))
        Traceback (most recent call last):
        ...
        trajhf_rl.data.dataset.DatasetError: ds/train/future.memmap: 1 non-finite value(s), the first in scene 1
    """
    for key, leaf in td.items(include_nested=True, leaves_only=True):
        if not leaf.is_floating_point() or leaf.numel() == 0:
            continue
        rows = max(1, chunk_elements // max(1, leaf[0].numel()))
        for i in range(0, leaf.shape[0], rows):
            bad = ~torch.isfinite(leaf[i : i + rows])
            if bad.any():
                name = "/".join(key) if isinstance(key, tuple) else key
                first = i + int(bad.reshape(bad.shape[0], -1).any(-1).nonzero()[0])
                total = int(bad.sum()) + sum(
                    int((~torch.isfinite(leaf[j : j + rows])).sum()) for j in range(i + rows, leaf.shape[0], rows)
                )
                raise DatasetError(
                    f"{Path(folder) / name}.memmap: {total} non-finite value(s), the first in scene {first}"
                )


def check_memmaps(folder: Path) -> int:
    """Check a memory-mapped split before anything opens it: every ``meta.json`` parses, every leaf's
    ``.memmap`` file exists and has exactly the bytes its shape and dtype need, and every leaf has the
    same number of rows. Returns the rows. Nothing is written (a short file is never re-extended).

    Raises :class:`DatasetError` naming the file, what was expected and what was found."""
    rows: set[int] = set()

    def walk(d: Path) -> None:
        meta_file = d / "meta.json"
        try:
            meta = read_json(meta_file, DatasetError)
        except FileNotFoundError:
            raise DatasetError(f"{meta_file}: missing (the split is incomplete)") from None
        if not isinstance(meta, dict):
            raise DatasetError(f"{meta_file}: expected a JSON object, got {type(meta).__name__}")
        for key, entry in meta.items():
            if not isinstance(entry, dict):
                continue
            if entry.get("type") == "TensorDict":
                walk(d / key)
                continue
            if "shape" not in entry or "dtype" not in entry:
                continue
            shape, dtype = entry["shape"], entry["dtype"]
            if (
                not isinstance(shape, list)
                or not all(isinstance(x, int) and 0 <= x < 2**40 for x in shape)
                or dtype not in _DTYPE_BYTES
            ):
                raise DatasetError(f"{meta_file}: field '{key}' has shape {shape!r} / dtype {dtype!r}")
            f = d / f"{key}.memmap"
            need = _DTYPE_BYTES[dtype] * math.prod(shape)
            if not f.is_file():
                if need == 0:  # an empty split writes no data files
                    rows.add(shape[0] if shape else 0)
                    continue
                raise DatasetError(f"{f}: missing (field '{key}', expected {need} bytes)")
            have = f.stat().st_size
            if have != need:
                raise DatasetError(
                    f"{f}: {have} bytes, expected {need} for shape {tuple(shape)} {dtype} (truncated or damaged)"
                )
            if shape:
                rows.add(shape[0])

    walk(Path(folder))
    if len(rows) > 1:
        raise DatasetError(f"{folder}: fields disagree on the number of scenes ({sorted(rows)})")
    return rows.pop() if rows else 0


class SceneDataset:
    """A dataset folder: its card and lazily memory-mapped splits.

    Examples:
        >>> ds = SceneDataset("data/highway-normal")  # doctest: +SKIP
        >>> batch = next(iter(ds.dataloader("train", batch_size=32)))  # doctest: +SKIP
        >>> batch["future"].shape  # doctest: +SKIP
        torch.Size([32, 8, 3])
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        card = self.path / CARD
        if not card.is_file():
            raise DatasetError(f"{self.path}: not a dataset (no {CARD}; an interrupted write leaves none)")
        self.card = read_json(card, DatasetError)
        if not isinstance(self.card, dict):
            raise DatasetError(f"{card}: expected a JSON object, got {type(self.card).__name__}")
        for field in ("schema_version", "schema", "num_scenes"):
            if field not in self.card:
                raise DatasetError(f"{card}: field '{field}' missing (not a trajhf-rl dataset card)")
        if self.card.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(
                f"{card}: schema_version {self.card.get('schema_version')}, this trajhf-rl reads "
                f"{SCHEMA_VERSION}; regenerate the dataset"
            )
        for field, kind in (("schema", dict), ("splits", dict), ("num_scenes", int)):
            if field in self.card and (not isinstance(self.card[field], kind) or isinstance(self.card[field], bool)):
                raise DatasetError(f"{card}: field '{field}' must be a JSON {'object' if kind is dict else 'integer'}")
        try:
            self.schema = SceneSchema.from_dict(self.card["schema"])
        except (TypeError, ValueError, KeyError, AttributeError) as e:
            raise DatasetError(f"{card}: field 'schema' is not a scene schema ({e})") from None
        self._splits: dict[str, TensorDict] = {}

    def split(self, name: str) -> TensorDict:
        """The memory-mapped TensorDict of a split (nothing is read until indexed)."""
        if name not in SPLITS:
            raise DatasetError(f"unknown split '{name}', expected one of {SPLITS}")
        if name not in self._splits:
            d = self.path / name
            if not d.is_dir():
                raise DatasetError(f"{d}: split folder missing")
            rows = check_memmaps(d)
            want = (self.card.get("splits") or {}).get(name)
            if want is not None and rows != want:
                raise DatasetError(f"{d}: {rows} scenes on disk, the card ({self.path / CARD}) says {want}")
            try:
                td = TensorDict.load_memmap(d)
            except Exception as e:  # anything check_memmaps did not foresee: name the split, never a traceback
                raise DatasetError(f"{d}: cannot be read ({type(e).__name__}: {e})") from e
            check_finite(td, d)
            self._splits[name] = td
        return self._splits[name]

    def __len__(self) -> int:
        return int(self.card["num_scenes"])

    def dataloader(self, split: str, batch_size: int, *, shuffle: bool = True, seed: int = 0, drop_last: bool = False):
        """A DataLoader of batched TensorDicts read from the memmap one batch at a time."""
        td = self.split(split)
        g = torch.Generator().manual_seed(seed)
        return torch.utils.data.DataLoader(
            range(td.batch_size[0]),
            batch_size=batch_size,
            shuffle=shuffle,
            generator=g,
            drop_last=drop_last,
            collate_fn=lambda idx: td[torch.as_tensor(idx)],
        )

    def replay_buffer(self, split: str, batch_size: int, *, without_replacement: bool = True):
        """A TorchRL ReplayBuffer sampling straight from the memmap storage."""
        from torchrl.data import ReplayBuffer, TensorStorage
        from torchrl.data.replay_buffers.samplers import RandomSampler, SamplerWithoutReplacement

        td = self.split(split)
        sampler = SamplerWithoutReplacement() if without_replacement else RandomSampler()
        rb = ReplayBuffer(storage=TensorStorage(td), sampler=sampler, batch_size=batch_size)
        return rb

    def iter_batches(self, split: str, batch_size: int) -> Iterator[TensorDict]:
        """Sequential batches (no shuffling)."""
        td = self.split(split)
        for i in range(0, td.batch_size[0], batch_size):
            yield td[i : i + batch_size]
