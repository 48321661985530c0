"""The whole TrajHF pipeline for one style (data -> pretraining -> preference mining -> reward model
-> DPGRPO finetuning -> safety rounds -> evaluation -> report).

    python recipes/pipeline/pipeline.py style=aggressive out=DIR [key=value ...] [--print-config]

A thin main over :func:`trajhf_rl.pipeline.run_pipeline` (the same as ``trajhf-rl pipeline``).
"""

import sys

from trajhf_rl.pipeline import DEFAULT_CONFIG, effective_config, run_pipeline  # noqa: F401  (read by --help)


def main(argv: list[str] | None = None) -> dict:
    from trajhf_rl.training.entrypoints import show_logs

    show_logs()
    return run_pipeline(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    from trajhf_rl.training.entrypoints import run_script

    run_script(main)
