"""Build a style's semi-synthetic pairs and train its Bradley-Terry reward model.

    python recipes/reward_model/train.py [key=value ...] [--print-config] [--help]

A thin main over the library's entry point
:func:`trajhf_rl.training.reward_model.train_reward_model`: the defaults and the meaning
of every key are in its config (``--help`` prints it).
"""

import sys

from trajhf_rl.training.reward_model import DEFAULT_CONFIG, train_reward_model  # noqa: F401  (DEFAULT_CONFIG: --help and --print-config read it)


def main(argv: list[str] | None = None) -> dict:
    return train_reward_model(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    from trajhf_rl.training.entrypoints import run_script, show_result

    run_script(main, lambda r: show_result({k: v for k, v in r.items() if k != "calibration"}))
