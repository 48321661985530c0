import pytest
import torch

from trajhf_rl.evaluation.metrics import displacement_metrics, diversity, pairwise_diversity


def test_displacement_hand_computed():
    gt = torch.zeros(1, 8, 3)
    gt[0, :, 0] = torch.arange(1, 9.0)
    pred = gt[:, None].repeat(1, 3, 1, 1)
    pred[0, 1, :, 1] += 3.0  # off by 3 m everywhere
    pred[0, 2, -1, 0] += 4.0  # only the last point off by 4 m
    m = displacement_metrics(pred, gt)
    assert m["min_ade"].item() == pytest.approx(0.0)
    assert m["mean_ade"].item() == pytest.approx((0 + 3 + 4 / 8) / 3)
    assert m["min_fde"].item() == pytest.approx(0.0)
    assert m["mean_fde"].item() == pytest.approx((0 + 3 + 4) / 3)


def test_displacement_bad_shapes():
    with pytest.raises(ValueError, match=r"expected predictions \[B, K, L, D\]"):
        displacement_metrics(torch.zeros(2, 8, 2), torch.zeros(2, 8, 2))
    with pytest.raises(ValueError, match="disagree"):
        displacement_metrics(torch.zeros(2, 4, 8, 2), torch.zeros(2, 6, 2))


def _line(k: int, offsets) -> torch.Tensor:
    t = torch.zeros(1, k, 8, 2)
    t[..., 0] = torch.arange(1, 9.0) * 2.0
    for i, o in enumerate(offsets):
        t[0, i, :, 1] += o
    return t


def test_diversity_closed_forms():
    # every plan starts at the ego (origin); a straight plan of length D sweeps (D + 4.8) x 2.0 m^2
    assert diversity(_line(3, [0, 0, 0])).item() == pytest.approx(0.0)
    fwd_back = _line(2, [0, 0])
    fwd_back[0, 1, :, 0] *= -1  # the second plan drives backwards: the two share only the ego box
    a, o = (16 + 4.8) * 2.0, 4.8 * 2.0
    assert diversity(fwd_back).item() == pytest.approx(1 - a / (2 * a - o), abs=5e-3)  # 0.25 m grid
    half = _line(2, [0, 0])
    half[0, 1, :, 0] *= 0.5  # same line, half as long: union = the long footprint
    a_l, a_s = (16 + 4.8) * 2.0, (8 + 4.8) * 2.0
    assert diversity(half).item() == pytest.approx(1 - (a_l + a_s) / (2 * a_l), abs=5e-3)  # 0.25 m grid


def test_pairwise_diversity():
    assert pairwise_diversity(_line(2, [0, 3.0])).item() == pytest.approx(3.0)
