import math

import pytest
import torch

from trajhf_rl.training.selection import CheckpointSelector


def _set(m: torch.nn.Linear, value: float) -> torch.nn.Linear:
    with torch.no_grad():
        m.weight.fill_(value)
        m.bias.fill_(value)
    return m


def test_keeps_the_best_style_among_the_checks_within_the_normal_bound():
    m = torch.nn.Linear(2, 1)
    sel = CheckpointSelector(max_ratio=1.5)
    checks = [  # (iteration, style, normal): the bound is 1.5 x 0.2 = 0.3
        (0, 5.0, 0.2),
        (10, 4.0, 0.25),
        (20, 3.0, 0.31),  # best style but breaks the bound
        (30, 3.5, 0.30),  # on the bound: eligible
        (40, 3.9, 0.1),  # eligible, worse style than 30
    ]
    for it, style, normal in checks:
        sel.consider(it, style=style, normal=normal, module=_set(m, float(it)))
    assert sel.bound == pytest.approx(0.3)
    assert sel.best_iteration == 30 and sel.best_style == 3.5
    assert [c["eligible"] for c in sel.history] == [True, True, False, True, True]
    assert [c["kept"] for c in sel.history] == [True, True, False, True, False]
    _set(m, -1.0)
    sel.restore(m)
    assert torch.all(m.weight == 30.0) and torch.all(m.bias == 30.0)


def test_the_kept_weights_are_a_copy_not_a_view():
    m = _set(torch.nn.Linear(2, 1), 1.0)
    sel = CheckpointSelector()
    sel.consider(0, style=1.0, normal=1.0, module=m)
    _set(m, 7.0)  # training goes on in place
    sel.restore(m)
    assert torch.all(m.weight == 1.0)


def test_every_check_breaking_the_bound_keeps_the_pretrained_weights():
    m = _set(torch.nn.Linear(2, 1), 0.0)
    sel = CheckpointSelector(max_ratio=1.2)
    sel.consider(0, style=5.0, normal=0.1, module=m)
    for it in (10, 20):
        sel.consider(it, style=1.0, normal=0.5, module=_set(m, float(it)))
    assert sel.summary()["selected_iteration"] == 0
    sel.restore(m)
    assert torch.all(m.weight == 0.0)


def test_state_dict_round_trip_resumes_the_selection():
    m = torch.nn.Linear(2, 1)
    a = CheckpointSelector(max_ratio=1.3)
    a.consider(0, style=5.0, normal=0.1, module=_set(m, 0.0))
    a.consider(10, style=4.0, normal=0.12, module=_set(m, 10.0))
    b = CheckpointSelector()
    b.load_state_dict(a.state_dict())
    b.consider(20, style=4.5, normal=0.1, module=_set(m, 20.0))  # worse than the kept 4.0
    assert b.best_iteration == 10 and b.bound == pytest.approx(0.13)
    b.restore(m)
    assert torch.all(m.weight == 10.0)


@pytest.mark.parametrize("ratio", [0.9, math.nan, math.inf, "1.2"])
def test_bad_ratio_is_refused(ratio):
    with pytest.raises(ValueError, match="max_ratio"):
        CheckpointSelector(max_ratio=ratio)


def test_non_finite_figures_and_restore_before_a_check_are_refused():
    m = torch.nn.Linear(2, 1)
    sel = CheckpointSelector()
    with pytest.raises(RuntimeError, match="no check"):
        sel.restore(m)
    with pytest.raises(ValueError, match="non-finite"):
        sel.consider(0, style=math.nan, normal=0.1, module=m)
