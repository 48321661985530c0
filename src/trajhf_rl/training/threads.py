"""Torch threads that hold up on a shared CPU: ``threads: auto`` in the recipes and the pipeline.

On a small CPU shared with other programs, more torch threads are not always faster: when another
process takes one of two cores, a 2-thread step waits at every parallel region for the thread that
lost its core, and runs several times slower than with one thread (measured by
benchmarks/threads_under_load.py; docs/pipeline.md, "How long the main job takes, and a busy
machine"). Which setting wins depends on the load at the moment, and the load changes during a
run (the pipeline's own stages side by side, a user's browser, a CI neighbour).
:class:`ThreadTuner` therefore times a few training steps with one thread and with all cores,
keeps the faster for the next ``every`` steps, and probes again.

Examples:
    >>> from trajhf_rl.training.threads import apply_threads
    >>> apply_threads(1) is None  # a number: that many threads, nothing to tune
    True
    >>> tuner = apply_threads("auto")  # a tuner: call tick() once per training step
    >>> tuner.tick()
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable


def available_cores() -> int:
    """The CPUs this process may use: its affinity mask (else the CPU count), shared among the
    processes torchrun started on this machine (``LOCAL_WORLD_SIZE``), at least 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    try:
        local = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        local = 1
    return max(1, cores // local)


class ThreadTuner:
    """Choose the faster torch thread count, 1 or ``max_threads``, by timing the training loop's steps.

    Call :meth:`tick` once per step, at the same point of the loop: the time between two ticks is one
    step under the setting in force. A probe runs ``probe`` steps with each setting (the first of
    each is a warm-up and not counted) and keeps the setting with the shortest step for ``every``
    steps; then it probes again, so the choice follows the machine's load. When a probe confirms the
    previous choice the interval doubles (up to ``8 * every``): on a steadily busy machine the probe
    of the slow setting, a few steps at several times the step time, is paid ever more rarely.

    Examples:
        >>> clock = iter(float(t) for t in range(100))
        >>> chosen = []
        >>> tuner = ThreadTuner(2, every=5, probe=2, clock=lambda: next(clock), set_threads=chosen.append)
        >>> for _ in range(6):
        ...     tuner.tick()
        >>> chosen[:2], tuner.threads  # probed 1, then 2 (equal step times: the fewer threads win)
        ([1, 2], 1)
    """

    def __init__(
        self,
        max_threads: int,
        *,
        every: int = 200,
        probe: int = 3,
        clock: Callable[[], float] = time.perf_counter,
        set_threads: Callable[[int], None] | None = None,
    ):
        if max_threads < 1 or every < 1 or probe < 2:
            raise ValueError(
                f"ThreadTuner: need max_threads >= 1, every >= 1, probe >= 2; got {max_threads}, {every}, {probe}"
            )
        if set_threads is None:
            import torch

            set_threads = torch.set_num_threads
        self.choices = [1] if max_threads == 1 else [1, max_threads]
        self.every, self.probe, self.clock, self._set = every, probe, clock, set_threads
        self.threads = 1
        self.history: list[tuple[int, dict[int, float]]] = []  # (step, {threads: best step seconds}) per probe
        self._plan: list[int] = []  # the settings of the coming steps
        self._times: dict[int, list[float]] = {}
        self._last: float | None = None
        self._current: int | None = None
        self._step = 0
        self._choice: int | None = None
        self._interval = every
        self.steps_with: dict[int, int] = {n: 0 for n in self.choices}  # steps run under each setting
        self._probing = False  # the step now running belongs to a probe
        self._counted = False  # ... and is timed (not its setting's warm-up)

    def _use(self, n: int) -> None:
        if n != self._current:
            self._set(n)
            self._current = n
        self.threads = n

    def _new_probe(self) -> None:
        self._times = {n: [] for n in self.choices}
        self._plan = [n for n in self.choices for _ in range(self.probe)]

    def tick(self) -> None:
        """Mark a step boundary: record the step just ended, set the threads of the next one."""
        now = self.clock()
        if self._last is not None and self._probing and self._counted:
            self._times[self.threads].append(now - self._last)
        self._last = now
        if len(self.choices) == 1:
            self._use(1)
            return
        if not self._plan:
            if self._times and all(self._times.values()):  # a probe just ended: keep the faster setting
                best = {n: min(t) for n, t in self._times.items()}
                self.history.append((self._step, best))
                self._times = {}
                choice = min(best, key=lambda n: (best[n], n))
                self._interval = min(2 * self._interval, 8 * self.every) if choice == self._choice else self.every
                self._choice = choice
                self._plan = [choice] * self._interval
            else:
                self._new_probe()
        n = self._plan.pop(0)
        self._probing = bool(self._times)
        # the first step of each setting in a probe is a warm-up (the thread pool resizes): not counted
        self._counted = self._probing and len(self._plan) % self.probe != self.probe - 1
        self._use(n)
        self.steps_with[n] += 1
        self._step += 1

    def summary(self) -> dict:
        """What the tuner did, for a run's summary: steps per thread count and each probe's best step
        times (ms)."""
        return {
            "auto": True,
            "steps_with_threads": {str(n): c for n, c in self.steps_with.items()},
            "probes": [
                {"step": s, "ms_per_step": {str(n): round(t * 1000, 2) for n, t in best.items()}}
                for s, best in self.history
            ],
        }


def apply_threads(value: int | str, *, every: int = 200, probe: int = 3) -> ThreadTuner | None:
    """Set torch's thread count from a config value: a number (that many threads; returns None) or
    ``"auto"`` (starts with one thread; returns the :class:`ThreadTuner` the training loop ticks)."""
    import torch

    if isinstance(value, str) and value.strip().lower() == "auto":
        torch.set_num_threads(1)
        return ThreadTuner(available_cores(), every=every, probe=probe)
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"threads: expected a number of torch threads or 'auto', got {value!r}") from None
    if n < 1:
        raise ValueError(f"threads: expected >= 1 (or 'auto'), got {n}")
    torch.set_num_threads(n)
    return None


def threads_summary(tuner: ThreadTuner | None) -> dict:
    """The thread setting a run used: the tuner's :meth:`ThreadTuner.summary`, else the fixed count."""
    if tuner is not None:
        return tuner.summary()
    import torch

    return {"auto": False, "threads": torch.get_num_threads()}


def tick(tuner: ThreadTuner | None) -> None:
    """``tuner.tick()`` when there is a tuner (``threads: auto``)."""
    if tuner is not None:
        tuner.tick()
