"""What the command groups share: argument types with bounds, the scene-schema options, the dataset
card summary and the parser class."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

DEFAULT_STYLES = ("normal", "aggressive", "defensive")


def _schema(args: argparse.Namespace):
    from trajhf_rl.data.schema import RasterConfig, SceneSchema

    r = RasterConfig(rows=args.raster_rows, cols=args.raster_cols, resolution=args.raster_resolution)
    return SceneSchema(max_agents=args.max_agents, raster=r)


def _bounded(kind, lo=None, hi=None, *, strict_lo=False):
    """An argparse type: ``kind`` with bounds, and a message naming them."""

    def parse(raw: str):
        try:
            v = kind(raw)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if kind is int else 'a number'}, got {raw!r}"
            ) from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {raw!r}")
        if lo is not None and (v <= lo if strict_lo else v < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict_lo else '>='} {lo}, got {raw}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {raw}")
        return v

    parse.__name__ = kind.__name__
    return parse


POS_INT = _bounded(int, 1)
NONNEG_INT = _bounded(int, 0)
POS_FLOAT = _bounded(float, 0.0, strict_lo=True)
PORT = _bounded(int, 0, 65535)
FRACTION = _bounded(float, 0.0, 1.0)
STRIDE_S = _bounded(float, 0.05, 600.0)  # seconds between scenes: at least a recording step, at most 10 min
MAX_SCENES = 10_000_000  # scenes one dataset command writes (about 30 GB at 3 KB a scene)
SCENES = _bounded(int, 1, MAX_SCENES)


def _add_schema_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-agents", type=POS_INT, default=16, help="neighbour agents kept per scene (nearest first)")
    p.add_argument("--raster-rows", type=POS_INT, default=80, help="BEV raster cells along x")
    p.add_argument("--raster-cols", type=POS_INT, default=32, help="BEV raster cells along y")
    p.add_argument("--raster-resolution", type=POS_FLOAT, default=1.25, help="BEV raster metres per cell")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _card_summary(card: dict) -> str:
    st = card.get("statistics", {}).get("style", {})

    def med(k: str) -> str:
        v = st.get(k, {})
        return f"{v['median']:.2f} [{v['q25']:.2f}, {v['q75']:.2f}]" if v.get("n") else "n/a"

    suite = card.get("suite", {}).get("name", "-") if isinstance(card.get("suite"), dict) else "-"
    secs = card.get("seconds", float("nan"))
    lines = [
        f"source: {card.get('source')}   style: {card.get('style')}   suite: {suite}",
        f"scenes: {card['num_scenes']} from {card['num_recordings']} recordings   splits: {card['splits']}",
        f"schema v{card['schema_version']}   seed: {card.get('seed', '-')}   generated in {secs:.1f} s",
        f"speed m/s median [IQR]: {med('speed')}   headway s: {med('headway')}",
        f"|acc| m/s^2: {med('acc_abs')}   jerk m/s^3: {med('jerk')}",
    ]
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    """Argument parser whose help texts show each option's default (the sub-commands inherit it)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)


def _named_checkpoint(item: str, flag: str) -> tuple[str, str]:
    name, _, path = item.rpartition("=") if "=" in item else (Path(item).parent.name or item, "", item)
    if not (Path(path) / "config.json").is_file():
        raise FileNotFoundError(f"{flag} {item}: no planner checkpoint (config.json) in {path}")
    return name, path
