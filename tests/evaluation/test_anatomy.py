"""Collision anatomy (trajhf_rl.evaluation.anatomy): what the safety checks saw before a collision."""

import json
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.evaluation.anatomy import EpisodeAnatomy, Replan, anatomy_summary, classify, collision_anatomy
from trajhf_rl.evaluation.stats import binomial_ci


class Straight(torch.nn.Module):
    """A stand-in planner: all K samples straight along the ego's heading at ``speed`` m/s."""

    def __init__(self, speed: float) -> None:
        super().__init__()
        self.speed = speed
        self.schema = SceneSchema()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def plan(self, scenes, k, generator=None):
        t = torch.arange(1, self.schema.future + 1, dtype=torch.float32) * 0.5
        one = torch.stack([self.speed * t, 0 * t, 0 * t], -1)
        samples = one.expand(scenes.batch_size[0], k, -1, -1).clone()
        return TensorDict({"samples": samples, "plan": samples[:, 0]}, batch_size=scenes.batch_size)


def test_a_planner_that_never_slows_rear_ends_the_leader_with_no_safe_sample():
    """At 45 m/s straight on, every episode ends in an at-fault collision with the car ahead, and the
    replans before it had no sample passing the collision check (its samples are all the same plan)."""
    eps = collision_anatomy(Straight(45.0), "highway", range(2), k=2, duration_s=15.0)
    assert len(eps) == 2 and all(e.collided for e in eps)
    for e in eps:
        assert e.kind == "ahead" and e.cause == "no sample passed"
        assert 0 < e.t_collision <= 15.0 and e.replans and e.replans[0].t == 0
        assert set(e.replans[0].passed) == {"collision", "drivable_area", "safe_distance", "ttc"}
        assert all(0 <= n <= 2 for r in e.replans for n in r.passed.values())
        assert e.replans[-1].passed["collision"] == 0 and e.replans[-1].gap < e.replans[0].gap


def test_summary_counts_and_the_wilson_interval():
    r = Replan(0.0, 30.0, 20.0, 25.0, 30.0, {"collision": 0}, 4)
    eps = [EpisodeAnatomy(0, False, replans=[r]), EpisodeAnatomy(1, True, 1.0, "ahead", "no sample passed", [r])]
    eps += [EpisodeAnatomy(s, False) for s in range(2, 10)]
    s = anatomy_summary(eps)
    assert (s["episodes"], s["collisions"], s["kinds"], s["causes"]) == (10, 1, {"ahead": 1}, {"no sample passed": 1})
    assert s["collision_rate_ci95"] == pytest.approx(list(binomial_ci(1, 10)))
    assert (s["replans"], s["replans_no_passing_sample"]) == (2, 2)


def test_classify_reads_only_the_window_before_the_collision():
    early_empty = Replan(0.5, 30.0, 10.0, 25.0, 30.0, {"collision": 0}, 8)  # 4.5 s before: outside 2 s
    late = Replan(4.5, 30.0, 10.0, 25.0, 30.0, {"collision": 3}, 8)
    ep = EpisodeAnatomy(0, True, 5.0, "side", replans=[early_empty, late])
    assert classify(ep, window_s=2.0) == "passed, no braking"
    assert classify(ep, window_s=5.0) == "no sample passed"
    assert classify(EpisodeAnatomy(0, False, replans=[late])) is None


def test_cli_anatomy(tmp_path):
    from tests.conftest import tiny_planner

    from trajhf_rl.diffusion.actions import ActionNormalizer

    d = tmp_path / "tiny"
    tiny_planner(normalizer=ActionNormalizer(torch.tensor([[10.0, 0.0]] * 8), torch.ones(8, 2))).save_pretrained(d)
    out = tmp_path / "a.json"
    r = subprocess.run(
        [sys.executable, "-m", "trajhf_rl", "eval", "anatomy", "--checkpoint", str(d), "--episodes", "1"]
        + ["--duration", "1", "--k", "2", "--quiet", "--json", "--out", str(out)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 1 and summary["replans"] >= 1
    assert json.loads(out.read_text())["episodes"][0]["seed"] == 0  # tuning seeds by default
