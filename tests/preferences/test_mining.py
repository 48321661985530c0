import pytest
import torch

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.keys import PREF
from trajhf_rl.preferences.mining import highway_rules, mine_preferences, ngsim_normal_driving, ngsim_rules


def straight(v: float, y_end: float = 0.0) -> torch.Tensor:
    t = torch.arange(1, 9.0) * 0.5
    return torch.stack([v * t, torch.linspace(y_end / 8, y_end, 8), torch.zeros(8)], -1)


def highway_batch():
    td = empty_scenes(4)
    td["ego", "state"][:, 0] = 25.0
    td["ego", "history_mask"][:] = True
    td["ego", "history"][:, :, 0] = torch.tensor([-50.0, -37.5, -25.0, -12.5])
    fut = [straight(28.0), straight(25.2), straight(25.0, 3.6), straight(30.0)]  # faster / same / lane change / faster
    cf = [straight(25.0), straight(25.0), straight(25.0), straight(25.0)]
    td["future"] = torch.stack(fut)
    td.set(PREF.counterfactual, torch.stack(cf))
    td["ego", "state"][3, 1] = 2.0  # scene 3 already accelerating hard at t = 0: under way
    return td


def test_highway_rules_and_key_frames():
    keep, counts = highway_rules(highway_batch(), "aggressive")
    assert keep.tolist() == [True, False, True, False]
    assert counts["rule_speed"] == 2 and counts["rule_lane_change"] == 1
    assert counts["dropped_under_way"] == 1 and counts["key_frames"] == 2
    keep_d, counts_d = highway_rules(highway_batch(), "defensive")
    assert not keep_d[0] and counts_d["rule_speed"] == 0  # faster is not defensive


def test_highway_rules_need_counterfactuals():
    td = empty_scenes(2)
    with pytest.raises(KeyError, match="--counterfactual normal"):
        highway_rules(td, "aggressive")
    with pytest.raises(ValueError, match="knows"):
        highway_rules(highway_batch(), "sporty")


def ngsim_batch(n: int = 40):
    """4 recorded cars, 10 consecutive scenes each, speeds 10..20 m/s at constant speed, one neighbour at 15 m/s."""
    td = empty_scenes(n)
    td["ego", "state"][:, 0] = 15.0
    speeds = torch.linspace(10.0, 20.0, n)
    td["future"] = torch.stack([straight(float(v)) for v in speeds])
    td["ego", "state"][:, 0] = speeds  # constant speed: no acceleration
    td["recording_id"] = torch.arange(n) // 10  # 4 cars, 10 consecutive scenes each
    td["time"] = (torch.arange(n) % 10).float() * 0.5
    td["agents", "mask"][:, 0] = True
    td["agents", "pose"][:, 0, 0] = 30.0
    td["agents", "pose"][:, 0, 1] = 10.0  # not a leader: traffic speed only
    td["agents", "velocity"][:, 0, 0] = 15.0
    return td


def test_ngsim_percentiles_and_runs():
    td = ngsim_batch()
    keep, counts, thr = ngsim_rules(td, "aggressive")
    fast = counts["rule_fast_for_traffic"]
    assert fast == 10 and thr["speed_rel_p75"] > 0  # the fastest quarter
    assert counts["key_frames"] == 1 and counts["dropped_under_way"] == 9  # one run, its first scene kept
    assert keep.nonzero().flatten().tolist() == [30]


def test_ngsim_normal_driving_is_the_middle_of_every_rule():
    td = ngsim_batch()
    normal, counts = ngsim_normal_driving(td)
    # fast for traffic: the fastest quarter (car 3); slow for traffic: the slowest quarter (car 0)
    assert normal.tolist() == [False] * 10 + [True] * 20 + [False] * 10
    assert counts == {"input": 40, "dropped_aggressive_scenarios": 10, "dropped_defensive_scenarios": 10, "kept": 20}
    _, agg, _ = ngsim_rules(td, "aggressive")
    assert agg["preference_scenarios"] == counts["dropped_aggressive_scenarios"]


def test_model_rejection_drops_covered_scenes():
    class Oracle:
        """Returns the ground truth as every sample: every scene is covered."""

        def sample(self, scenes, k, generator=None, check=False):
            from tensordict import TensorDict

            fut = scenes["future"][:, None].expand(-1, k, -1, -1)
            return TensorDict({"samples": fut}, batch_size=[scenes.batch_size[0]])

    kept, info = mine_preferences(highway_batch(), "aggressive", "highway", Oracle(), reject_below=0.3)
    assert kept.batch_size[0] == 0 and info["counts"]["dropped_covered_by_planner"] == 2
    kept, info = mine_preferences(highway_batch(), "aggressive", "highway", None)
    assert kept.batch_size[0] == 2 and "dropped_covered_by_planner" not in info["counts"]
