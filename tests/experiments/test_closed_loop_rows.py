"""trajhf_rl.experiments.closed_loop_rows: what a closed-loop table says about the episodes it drove."""

from __future__ import annotations

from trajhf_rl.evaluation.closed_loop_eval import EPISODE_SEEDS
from trajhf_rl.experiments.closed_loop_rows import seed_line


def _res(first: int, episodes: int) -> dict:
    return {"episodes": episodes, "record": {"settings": {"seed": first}}}


def test_seed_line_names_the_test_set_and_its_range():
    line = seed_line(_res(EPISODE_SEEDS["test"], 100))
    assert line.startswith(f"episode seeds {EPISODE_SEEDS['test']} .. {EPISODE_SEEDS['test'] + 99}")
    assert "test set" in line and "no setting was chosen" in line


def test_seed_line_tuning_set_is_not_called_untuned():
    line = seed_line(_res(EPISODE_SEEDS["tuning"], 50))
    assert line == "episode seeds 0 .. 49, the tuning set"


def test_seed_line_other_seeds_name_only_the_range():
    assert seed_line(_res(123, 10)) == "episode seeds 123 .. 132"
