"""Tests of the experiment drivers in recipes/experiments/ (scripts, not a package: loaded from their files)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[2]


def load_driver(name: str) -> ModuleType:
    """``recipes/experiments/NAME.py`` as a fresh module."""
    spec = importlib.util.spec_from_file_location(f"driver_{name}", ROOT / "recipes" / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
