import pytest
import torch

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.evaluation.boe import boe, reward_model_judge, style_oracle_judge


def straight(v):
    t = torch.arange(1, 9.0) * 0.5
    return torch.stack([v * t, torch.zeros(8), torch.zeros(8)], -1)


def test_boe_closed_form_and_errors():
    res = boe(torch.tensor([[1, 0, -1, 1], [-1, -1, 1, 0]]))
    assert res["per_evaluator"] == [0.75, 0.5] and res["boe"] == pytest.approx(0.625) and res["scenes"] == 4
    with pytest.raises(ValueError, match="-1, 0 or \\+1"):
        boe(torch.tensor([2, 0]))


def test_style_oracle_prefers_the_plan_closer_to_the_style():
    td = empty_scenes(3)
    td["ego", "state"][:, 0] = 25.0
    td["future"] = torch.stack([straight(28.0)] * 3)  # the aggressive ground truth
    near = torch.stack([straight(27.5), straight(24.0), straight(28.0)])
    far = torch.stack([straight(24.0), straight(27.5), straight(28.0)])
    assert style_oracle_judge(td, near, far).tolist() == [1, -1, 0]


def test_reward_model_judge():
    class Speedy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = lambda td: None

        def forward(self, td, traj, cond=None):
            return traj[:, -1, 0]  # farther is better

    td = empty_scenes(2)
    a, b = torch.stack([straight(30.0), straight(20.0)]), torch.stack([straight(25.0), straight(25.0)])
    assert reward_model_judge(Speedy(), td, a, b).tolist() == [1, -1]
