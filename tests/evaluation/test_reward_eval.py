import pytest
import torch

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.evaluation.reward_eval import (
    calibration,
    pairwise_accuracy,
    tell_classifier_accuracy,
    velocity_features,
)
from trajhf_rl.keys import PREF


class FirstX(torch.nn.Module):
    """reward = x of the first waypoint."""

    def __init__(self):
        super().__init__()
        self.encoder = lambda td: None

    def forward(self, td, traj, cond=None):
        return traj[:, 0, 0]


def _pairs(chosen_x, rejected_x, raw_x):
    td = empty_scenes(len(chosen_x))
    for key, xs in ((PREF.chosen, chosen_x), (PREF.rejected, rejected_x), (PREF.raw, raw_x)):
        t = torch.zeros(len(xs), 8, 3)
        t[:, 0, 0] = torch.tensor(xs)
        td.set(key, t)
    return td


def test_pairwise_accuracy_against_autoencoded_and_raw_samples():
    td = _pairs([1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 2.0], [2.0, 2.0, 0.0, 0.0])
    assert pairwise_accuracy(FirstX(), td) == 0.75
    assert pairwise_accuracy(FirstX(), td, rejected_key=PREF.raw) == 0.5


def test_calibration_of_a_perfectly_confident_model():
    td = _pairs([100.0] * 5, [0.0] * 5, [0.0] * 5)  # sigmoid(100) = 1: always right, fully confident
    cal = calibration(FirstX(), td)
    assert cal["ece"] == pytest.approx(0.0, abs=1e-6)
    assert cal["count"] == [5, 5] and cal["observed"] == [0.0, 1.0]


def test_velocity_features_and_tell_classifier():
    t = torch.arange(1, 9.0) * 0.5
    traj = torch.stack([20.0 * t, torch.zeros(8)], -1)[None]
    f = velocity_features(traj)
    torch.testing.assert_close(f, torch.tensor([[20.0, 0.0, 20.0, 0.0, 0.0, 0.0]]))
    g = torch.Generator().manual_seed(0)
    human = torch.randn(200, 3, generator=g)
    separable = torch.randn(200, 3, generator=g) + torch.tensor([4.0, 0.0, 0.0])
    same = torch.randn(200, 3, generator=g)
    assert tell_classifier_accuracy(human[:100], separable[:100], human[100:], separable[100:]) > 0.95
    assert abs(tell_classifier_accuracy(human[:100], same[:100], human[100:], same[100:]) - 0.5) < 0.12
