"""Locate and import the repository's recipe scripts (``recipes/<name>.py``) as modules.

The recipes are thin scripts, not part of the installed package; the CLI, the pipeline recipe
and the tests call their ``main(argv)`` through :func:`load_recipe`.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

RECIPES_DIR = Path(__file__).resolve().parents[3] / "recipes"


def load_recipe(name: str) -> ModuleType:
    """``load_recipe("pretrain/pretrain")`` imports ``recipes/pretrain/pretrain.py`` (a fresh module each call)."""
    path = RECIPES_DIR / (name if name.endswith(".py") else f"{name}.py")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recipe (the recipes ship with the repository: pip install -e .)")
    spec = importlib.util.spec_from_file_location(f"trajhf_recipe_{path.parent.name}_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
