import math

import pytest
import torch

from trajhf_rl.diffusion.actions import ActionNormalizer, actions_to_trajectory, trajectory_to_actions, with_heading


def test_round_trip_exact():
    traj = torch.randn(5, 3, 8, 3, dtype=torch.float64) * 20
    back = actions_to_trajectory(trajectory_to_actions(traj))
    torch.testing.assert_close(back, traj[..., :2], rtol=0, atol=1e-12)
    a = trajectory_to_actions(traj)
    torch.testing.assert_close(a[..., 0, :], traj[..., 0, :2])  # first delta is from the origin


def test_heading_from_path():
    xy = torch.tensor([[1.0, 0.0], [2.0, 1.0], [2.0, 1.0], [2.0, 3.0]])
    h = with_heading(xy)[:, 2]
    assert h.tolist() == pytest.approx([0.0, math.pi / 4, math.pi / 4, math.pi / 2])


def test_normalizer_fit_and_errors():
    a = torch.randn(500, 8, 2) * torch.tensor([3.0, 0.5]) + torch.tensor([10.0, 0.0])
    n = ActionNormalizer.fit(a)
    z = n.normalize(a)
    torch.testing.assert_close(z.mean(0), torch.zeros(8, 2), atol=1e-4, rtol=0)
    torch.testing.assert_close(z.std(0), torch.ones(8, 2), atol=1e-3, rtol=0)
    torch.testing.assert_close(n.denormalize(z), a, atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match=r"do not match the normaliser fitted for \[L=8, 2\]"):
        n.normalize(torch.zeros(4, 6, 2))
    with pytest.raises(ValueError, match=r"expected actions \[N, L, 2\]"):
        ActionNormalizer.fit(torch.zeros(8, 2))
    assert ActionNormalizer.from_dict(n.to_dict()).std.tolist() == n.std.tolist()
