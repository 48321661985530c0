import torch

from trajhf_rl.modules.em import EMConfig, em_aggregate


def _line(offset_y: float, n: int) -> torch.Tensor:
    t = torch.zeros(n, 8, 2)
    t[..., 0] = torch.arange(1, 9.0) * 2
    t[..., 1] = offset_y
    return t


def test_heaviest_cluster_wins():
    s = torch.cat([_line(0.0, 5) + 0.05 * torch.randn(5, 8, 2), _line(6.0, 3)]).unsqueeze(0)
    plan, w = em_aggregate(s)
    assert plan.shape == (1, 8, 2)
    assert plan[0, :, 1].abs().max() < 0.2  # the 5-sample mode, not the 3-sample one
    assert torch.allclose(w.sum(-1), torch.ones(1))
    assert w.max().item() > 0.55


def test_single_mode_returns_its_mean():
    base = _line(1.0, 8)
    noise = torch.randn(8, 8, 2) * 0.1
    s = (base + noise).unsqueeze(0)
    plan, _ = em_aggregate(s, cfg=EMConfig(clusters=3))
    torch.testing.assert_close(plan[0], s[0].mean(0), atol=0.05, rtol=0)


def test_log_space_is_stable_far_apart_and_hard_mode():
    s = torch.cat([_line(0.0, 4), _line(1e4, 4) + 1e4]).unsqueeze(0)
    s = s.repeat(3, 1, 1, 1)
    for hard in (False, True):
        plan, w = em_aggregate(s, cfg=EMConfig(hard=hard))
        assert torch.isfinite(plan).all() and torch.isfinite(w).all()
        assert plan.shape == (3, 8, 2)
