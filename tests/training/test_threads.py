import pytest
import torch

from trajhf_rl.training.threads import ThreadTuner, apply_threads, threads_summary


def run(tuner_kwargs: dict, step_seconds, steps: int, warmup_seconds: float = 0.0):
    """Drive a ThreadTuner with a fake clock: each step lasts step_seconds(step, threads) (plus
    warmup_seconds on the first step after a change of setting). Returns the tuner and the threads of each step."""
    t = [0.0]
    applied = []
    tuner = ThreadTuner(2, clock=lambda: t[0], set_threads=applied.append, **tuner_kwargs)
    used = []
    for i in range(steps):
        before = len(applied)
        tuner.tick()
        used.append(tuner.threads)
        t[0] += step_seconds(i, tuner.threads) + (warmup_seconds if len(applied) > before else 0.0)
    return tuner, used


def test_keeps_the_faster_setting_and_follows_a_change_of_load():
    # idle: 2 threads are faster; from step 40 on another process competes: 2 threads become 7x slower
    def secs(i, n):
        if i < 40:
            return 1.0 if n == 2 else 1.3
        return 7.0 if n == 2 else 1.1

    tuner, used = run({"every": 10, "probe": 3}, secs, 80)
    assert used[:6] == [1, 1, 1, 2, 2, 2]  # the first probe
    assert used[6:16] == [2] * 10  # idle: 2 threads
    assert tuner.history[0][1] == pytest.approx({1: 1.3, 2: 1.0})
    busy = [best for step, best in tuner.history if step > 46]  # probes that timed the busy machine
    assert busy and all(best == pytest.approx({1: 1.1, 2: 7.0}) for best in busy)
    assert used[70:80] == [1] * 10  # busy: 1 thread between the probes


def test_the_warm_up_step_of_a_setting_is_not_counted():
    # the first step after each switch pays 5 s (pool resize): counted, it would make 2 threads lose
    tuner, used = run({"every": 10, "probe": 3}, lambda i, n: 1.0 if n == 2 else 1.3, 12, warmup_seconds=5.0)
    assert tuner.history[0][1] == pytest.approx({1: 1.3, 2: 1.0}) and used[6:12] == [2] * 6


def test_a_confirmed_choice_doubles_the_interval_up_to_eight_times():
    tuner, used = run({"every": 4, "probe": 2}, lambda i, n: 1.0 if n == 1 else 3.0, 200)
    steps = [s for s, _ in tuner.history]
    gaps = [b - a for a, b in zip(steps, steps[1:], strict=False)]
    assert gaps[:4] == [4 + 4, 8 + 4, 16 + 4, 32 + 4]  # the interval doubles (+ the probe's 4 steps)
    assert max(gaps) == 32 + 4  # capped at 8 * every
    assert used.count(2) == 2 * len(tuner.history) or used.count(2) == 2 * (len(tuner.history) + 1)


def test_one_core_never_probes():
    applied = []
    tuner = ThreadTuner(1, set_threads=applied.append)
    for _ in range(5):
        tuner.tick()
    assert set(applied) == {1} and tuner.threads == 1 and not tuner.history


def test_apply_threads_values():
    before = torch.get_num_threads()
    try:
        assert apply_threads("2") is None and torch.get_num_threads() == 2
        tuner = apply_threads("auto")
        assert isinstance(tuner, ThreadTuner) and torch.get_num_threads() == 1
        with pytest.raises(ValueError, match="threads: expected a number of torch threads or 'auto', got 'two'"):
            apply_threads("two")
        with pytest.raises(ValueError, match="expected >= 1"):
            apply_threads(0)
        with pytest.raises(ValueError, match="probe >= 2"):
            ThreadTuner(2, probe=1)
    finally:
        torch.set_num_threads(before)


def test_summary_counts_the_steps_of_each_setting_and_the_probe_times():
    tuner, used = run({"every": 10, "probe": 3}, lambda i, n: 0.002 if n == 2 else 0.003, 16)
    s = tuner.summary()
    assert s["steps_with_threads"] == {"1": used.count(1), "2": used.count(2)} == {"1": 3, "2": 13}
    assert s["probes"] == [{"step": 6, "ms_per_step": {"1": 3.0, "2": 2.0}}]
    assert threads_summary(tuner) == s
    assert threads_summary(None) == {"auto": False, "threads": torch.get_num_threads()}


def test_available_cores_are_shared_among_torchrun_processes(monkeypatch):
    from trajhf_rl.training.threads import available_cores

    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    alone = available_cores()
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert available_cores() == max(1, alone // 2)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", str(alone * 4))
    assert available_cores() == 1
