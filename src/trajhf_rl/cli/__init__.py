"""The ``trajhf-rl`` command line: data generation and inspection, preference mining, the training
entry points (``train pretrain|finetune|reward-model``), the one-command pipeline, evaluation
and human labeling. Heavy imports (torch, highway-env) happen only once a command runs, so ``--help``
answers at once."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from trajhf_rl import __version__
from trajhf_rl.cli.common import _Parser
from trajhf_rl.cli.data import add_data_commands
from trajhf_rl.cli.evaluate import add_eval_commands
from trajhf_rl.cli.label import add_label_commands
from trajhf_rl.cli.prefs import add_prefs_commands
from trajhf_rl.cli.train import add_train_commands

log = logging.getLogger("trajhf_rl")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="trajhf-rl", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true", help="tracebacks and INFO logging")
    p.add_argument("--version", action="version", version=f"trajhf-rl {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (add_data_commands, add_prefs_commands, add_train_commands, add_eval_commands, add_label_commands):
        add(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:  # e.g. `trajhf-rl data info --json | head`: the reader left; exit quietly
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115  (no flush error at interpreter exit)
        except OSError:
            pass
        return 0


# the commands whose trailing key=value overrides may also stand between and after the options
_OVERRIDE_DESTS = ("overrides", "finetune_args")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse a command line; ``key=value`` overrides are taken on both sides of an option
    (``pipeline --style aggressive source=commonroad --out DIR rounds=1``), anything else left over is
    an error naming it."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    dest = next((d for d in _OVERRIDE_DESTS if isinstance(getattr(args, d, None), list)), None)
    stray = [a for a in extra if dest is None or "=" not in a or a.startswith("-")]
    if stray:
        parser.error(f"unrecognized arguments: {' '.join(stray)}")
    if extra:
        setattr(args, dest, [*getattr(args, dest), *extra])
    return args


def _main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:  # data, schema, profile, config and checkpoint errors
        if args.verbose:
            raise
        print(f"trajhf-rl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("trajhf-rl: interrupted; nothing partial was left behind", file=sys.stderr)
        return 130
    except BrokenPipeError:
        raise
    except Exception as e:  # anything unforeseen: one line, the traceback only with -v
        if args.verbose:
            raise
        print(f"trajhf-rl: error: {type(e).__name__}: {e} (run with -v for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
