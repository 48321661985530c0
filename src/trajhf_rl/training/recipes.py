"""Locate and import the recipe scripts (``recipes/<name>.py``) as modules, and run them.

The recipes live at the repository's top level (``recipes/``) and ship in the wheel as the package
data ``trajhf_rl._recipes``: a clone and a regular ``pip install .`` find the same files. The CLI
(``trajhf-rl train ...``), the pipeline recipe and the tests call their ``main(argv)`` through
:func:`load_recipe`; every recipe answers ``--help`` and ``--print-config`` (:func:`recipe_flags`).

Example:
    >>> mod = load_recipe("finetune/finetune")
    >>> mod.DEFAULT_CONFIG.name
    'config.yaml'
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

_CHECKOUT_RECIPES = Path(__file__).resolve().parents[3] / "recipes"


def recipes_dir() -> Path:
    """The folder of the recipe scripts: the checkout's ``recipes/`` (a clone or ``pip install -e .``),
    else the copy installed with the package (``trajhf_rl/_recipes``)."""
    if (_CHECKOUT_RECIPES / "finetune" / "finetune.py").is_file():
        return _CHECKOUT_RECIPES
    installed = Path(__file__).resolve().parents[1] / "_recipes"
    if installed.is_dir():
        return installed
    raise FileNotFoundError(
        f"the recipes are neither in a checkout ({_CHECKOUT_RECIPES}) nor installed with the package ({installed})"
    )


RECIPES_DIR = recipes_dir()


def load_recipe(name: str) -> ModuleType:
    """``load_recipe("pretrain/pretrain")`` imports ``recipes/pretrain/pretrain.py`` (a fresh module each call)."""
    path = RECIPES_DIR / (name if name.endswith(".py") else f"{name}.py")
    if not path.is_file():
        known = sorted(str(q.relative_to(RECIPES_DIR).with_suffix("")) for q in RECIPES_DIR.glob("*/*.py"))
        raise FileNotFoundError(f"{path}: no such recipe (recipes: {', '.join(known)})")
    spec = importlib.util.spec_from_file_location(f"trajhf_recipe_{path.parent.name}_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


FINETUNE_ALIASES = {"refresh_steps": "refresh.steps"}


def recipe_keys(section: dict, recipe: str, bare: str | None = None, aliases: dict | None = None) -> dict:
    """A config section of another tool (the pipeline's ``pretrain``, ``reward_model`` or ``finetune``
    section, or a style file's) as keys of ``recipes/<recipe>.py``'s config: a dotted key passes as it is
    (``ppo.kl_coef``), a bare key is the recipe's top-level key if it has one (``objective``, ``device``),
    else a key of its ``bare`` section (``lr`` -> ``grpo.lr``); ``aliases`` rename keys first. An
    unknown key is a ``ValueError`` naming the recipe's config.

    Example:
        >>> recipe_keys({"steps": 100, "model": {"dim": 32}, "logger": "csv"}, "pretrain/pretrain", "train")
        {'train.steps': 100, 'model.dim': 32, 'logger': 'csv'}
    """
    import yaml

    from trajhf_rl.training.state import flatten_config

    path = RECIPES_DIR / Path(recipe).parent / "config.yaml"
    cfg = yaml.safe_load(path.read_text())
    out = {}
    for k, v in flatten_config(section).items():
        head = k.split(".")[0]
        if aliases and k in aliases:
            key = aliases[k]
        elif "." in k or (head in cfg and not isinstance(cfg[head], dict)):
            key = k
        elif bare and isinstance(cfg.get(bare), dict) and k in cfg[bare]:
            key = f"{bare}.{k}"
        else:
            where = f" (nor of its {bare} section)" if bare else ""
            raise ValueError(f"{k}: not a key of {path.relative_to(RECIPES_DIR.parent)}{where}")
        out[key] = v
    return out


def finetune_keys(section: dict) -> dict:
    """A ``finetune`` section (the pipeline's, or a style file's) as keys of recipes/finetune/config.yaml:
    bare keys of the recipe's ``grpo`` section (``lr`` -> ``grpo.lr``), other keys with their section or
    at the top level (:func:`recipe_keys`).

    Example:
        >>> finetune_keys({"alpha": 0.5, "ppo": {"kl_coef": 0.2}, "objective": "ppo", "refresh_steps": 0})
        {'grpo.alpha': 0.5, 'ppo.kl_coef': 0.2, 'objective': 'ppo', 'refresh.steps': 0}
    """
    try:
        return recipe_keys(section, "finetune/finetune", "grpo", FINETUNE_ALIASES)
    except ValueError as e:
        raise ValueError(f"finetune.{e}") from None


def recipe_help(mod: ModuleType, prog: str | None = None) -> str:
    """A recipe's help text: its docstring, how overrides work, and its config file (keys, defaults and
    the comments that explain them)."""
    cfg = getattr(mod, "DEFAULT_CONFIG", None)
    prog = prog or f"python {Path(mod.__file__).relative_to(RECIPES_DIR.parent)}"
    lines = [
        f"usage: {prog} [key=value ...] [--print-config] [-v]",
        "",
        (mod.__doc__ or "").strip(),
        "",
        "Overrides are dotted keys of the config below (section.key=value, values as YAML); an unknown key",
        "or a value of the wrong type is an error. --print-config prints the resolved config and exits;",
        "-v shows tracebacks.",
    ]
    if cfg is not None and Path(cfg).is_file():
        lines += ["", f"config ({Path(cfg).name}, the defaults):", "", Path(cfg).read_text().rstrip()]
    return "\n".join(lines) + "\n"


def recipe_flags(mod: ModuleType, argv: list[str], prog: str | None = None) -> bool:
    """Answer ``-h``/``--help`` (the recipe's help) and ``--print-config`` (the config after the other
    arguments' overrides, as YAML: the recipe's ``resolve_config(argv)`` when it has one) on stdout; True
    when one was answered (the recipe is not run)."""
    if "-h" in argv or "--help" in argv:
        sys.stdout.write(recipe_help(mod, prog))
        return True
    if "--print-config" in argv:
        import yaml

        from trajhf_rl.training.config import load_config

        rest = [a for a in argv if a != "--print-config"]
        resolve = getattr(mod, "resolve_config", None)  # a recipe that adds to its config (the pipeline)
        cfg = resolve(rest) if callable(resolve) else load_config(mod.DEFAULT_CONFIG, rest)
        sys.stdout.write(yaml.safe_dump(cfg, sort_keys=False))
        return True
    return False


def show_result(result) -> None:
    """Print a recipe's result dict as JSON (NaN and infinities as null)."""
    from trajhf_rl.jsonio import dumps

    if result is not None:
        sys.stdout.write(dumps(result, indent=2) + "\n")


def run_script(main, show=None) -> None:
    """Run a recipe's ``main()`` as a script: errors print one line naming what was wrong and exit 2
    (1 for an unforeseen error); ``-v`` anywhere on the command line (or ``TRAJHF_DEBUG=1``) shows the
    traceback instead. ``show`` prints the result (default: nothing)."""
    import os

    mod = sys.modules.get(getattr(main, "__module__", ""))
    verbose = "-v" in sys.argv[1:] or os.environ.get("TRAJHF_DEBUG") == "1"
    if "-v" in sys.argv[1:]:
        sys.argv = [a for a in sys.argv if a != "-v"]
    try:
        if mod is not None and recipe_flags(mod, sys.argv[1:]):
            return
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
