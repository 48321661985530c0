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


def run_script(main, show=None) -> None:
    """Run a recipe's ``main()`` as a script: errors print one line naming what was wrong and exit 2
    (1 for an unforeseen error); ``-v`` anywhere on the command line (or ``TRAJHF_DEBUG=1``) shows the
    traceback instead. ``show`` prints the result (default: nothing)."""
    import os
    import sys

    verbose = "-v" in sys.argv[1:] or os.environ.get("TRAJHF_DEBUG") == "1"
    if "-v" in sys.argv[1:]:
        sys.argv = [a for a in sys.argv if a != "-v"]
    try:
        out = main()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted; the run resumes with the same command\n")
        raise SystemExit(130) from None
    except (ValueError, FileNotFoundError, KeyError) as e:  # config, data and checkpoint errors
        if verbose:
            raise
        sys.stderr.write(f"{Path(sys.argv[0]).name}: error: {e}\n")
        raise SystemExit(2) from None
    except Exception as e:
        if verbose:
            raise
        name = Path(sys.argv[0]).name
        sys.stderr.write(f"{name}: error: {type(e).__name__}: {e} (run with -v for the traceback)\n")
        raise SystemExit(1) from None
    if show is not None:
        show(out)
