"""make_logger: TorchRL's loggers by name, a missing backend named with its install command."""

import importlib.util

import pytest

from trajhf_rl.training.state import LOGGERS, make_logger


def test_csv_logger_writes_scalars(tmp_path):
    logger = make_logger("csv", tmp_path, "logs")
    logger.log_scalar("train/reward_mean", 0.5, step=1)
    files = list(tmp_path.rglob("*.csv"))
    assert files and "0.5" in files[0].read_text()


def test_unknown_logger_lists_the_choices(tmp_path):
    with pytest.raises(ValueError, match="csv, tensorboard, wandb, mlflow"):
        make_logger("neptune", tmp_path)


@pytest.mark.parametrize("kind", [k for k, (m, _) in LOGGERS.items() if m and importlib.util.find_spec(m) is None])
def test_missing_backend_gives_install_hint(tmp_path, kind):
    with pytest.raises(ValueError, match=f"logger={kind} needs the .* pip install"):
        make_logger(kind, tmp_path)
