"""Finetune a pretrained planner toward a style: DPGRPO, PPO, Diffusion-DPO or SL.

    python recipes/finetune/finetune.py [key=value ...] [--print-config] [--help]

A thin main over the library's entry point
:func:`trajhf_rl.training.finetune.finetune`: the defaults and the meaning
of every key are in its config (``--help`` prints it).
"""

import sys

from trajhf_rl.training.finetune import DEFAULT_CONFIG, finetune  # noqa: F401  (DEFAULT_CONFIG: --help and --print-config read it)


def main(argv: list[str] | None = None) -> dict:
    return finetune(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    from trajhf_rl.training.entrypoints import run_script, show_result

    run_script(main, show_result)
