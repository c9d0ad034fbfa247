"""A wall-clock budget for one training run (TrainConfig.time_budget_min).

The run times its own steps and sets its length to what fits the budget: first at step 25
of its process, then again at every epoch's end from that epoch's steps, so a machine whose
speed changes (a shared machine's steal) gets a length that follows it. The cosine's phase
stays continuous through every change of length: from the step of a change the rest of
the cosine is stretched or squeezed over the new remainder, so the learning rate never
jumps and still reaches 0 at the end. A hard stop after any step keeps the bound if the
machine slows within an epoch. The plan rides in every checkpoint, so ``--resume`` follows
the same schedule. docs/design.md, "A time budget instead of a step count".
"""
from __future__ import annotations

import math
import time
from typing import Callable


def plan_steps(nominal: int, done: int, elapsed_s: float, step_s: float, budget_s: float, reserve_s: float) -> int:
    """Total optimizer steps of the run: ``nominal`` if they fit, else as many as fit.

    ``done`` steps already taken after ``elapsed_s`` seconds of the run; ``step_s`` seconds
    a step; ``reserve_s`` seconds kept for what follows the steps (validations, checkpoints).
    Never fewer than ``done`` (0 steps left when the budget is spent)."""
    left = budget_s - elapsed_s - reserve_s
    fit = done + max(0, math.floor(left / step_s)) if step_s > 0 else nominal
    return max(done, min(nominal, fit))


class RunClock:
    """The run's clock, length and schedule phase. ``budget_s`` None: no budget (the length
    stays ``nominal`` and the phase is ``step / nominal``, the plain cosine).

    ``saved``: a resumed run's :meth:`state` (seconds spent before this process, its
    length and phase segment, its measured step and validation times). The run's fixed
    shape: ``steps_per_epoch`` optimizer steps an epoch, ``val_items`` items a validation (0:
    none) at ``batch_size`` items a step. ``now`` gives seconds (a monotonic clock);
    ``started``: when this process's run began on that clock (default: now)."""

    PLAN_FROM, PLAN_AT = 5, 25
    """Steps of this process between which the first step time is measured; the first plan
    comes at the second (the first few steps wait for worker start-up and cold scene reads)."""
    SAVE_S = 2.0
    """Seconds kept for writing checkpoints after a validation (two ~135 MB files)."""

    def __init__(self, budget_s: float | None, nominal: int, start_step: int = 0, saved: dict | None = None, *,
                 steps_per_epoch: int, val_items: int, batch_size: int, cycle: int = 1,
                 now: Callable[[], float] = time.perf_counter, started: float | None = None):
        saved = saved or {}
        self.budget_s, self.nominal, self.start_step = budget_s, nominal, start_step
        self.steps_per_epoch, self.val_items, self.batch_size = steps_per_epoch, val_items, batch_size
        self.spent_s = float(saved.get("spent_s", 0.0))
        self.planned = bool(saved.get("planned", False))
        self.stopped = bool(saved.get("stopped", False))  # by the hard stop
        self.total = int(saved["total_steps"]) if self.planned or self.stopped else nominal
        # the phase is linear in the step from (s0, phi0) to (total, 1); (0, 0) = the plain cosine
        self.s0, self.phi0 = (int(saved["s0"]), float(saved["phi0"])) if self.planned else (0, 0.0)
        self.step_s = saved.get("step_s")  # seconds a step, last measured
        self.val_s = saved.get("val_s")  # seconds of the last validation with its checkpoints
        self.now = now
        self.t0 = now() if started is None else started  # this process's start on ``now``'s scale
        self.t_from = self.t_prev = None
        self.epoch_steps: list[float] = []  # the seconds of this epoch's steps
        # epochs whose step times differ by design (a drawn epoch, then TrainConfig.tp_echo - 1
        # cheaper echo epochs) are planned from the mean over the last ``cycle`` of them
        self.cycle, self.cycle_steps = max(1, int(cycle)), []

    def elapsed(self) -> float:
        """Seconds of this run so far, earlier processes included."""
        return self.spent_s + self.now() - self.t0

    def phase(self, step: int) -> float:
        """The cosine's phase in [0, 1] at ``step``: lr = peak x (1 + cos(pi x phase)) / 2."""
        if step >= self.total:
            return 1.0
        return self.phi0 + (1.0 - self.phi0) * (step - self.s0) / (self.total - self.s0)

    def val_estimate(self) -> float:
        """Seconds of one validation with its checkpoints: the last one measured, else one
        training item's share of a step per validation item."""
        if self.val_s is not None:
            return self.val_s
        return self.val_items * (self.step_s or 0.0) / self.batch_size + self.SAVE_S

    def after_step(self, step: int, epoch: int) -> bool:
        """Call after each optimizer step (``step`` = steps done). Plans at PLAN_AT; returns
        True when the run must stop now to stay within the budget."""
        if self.budget_s is None:
            return step >= self.total
        t, k = self.now(), step - self.start_step
        last = t - self.t_prev if self.t_prev is not None else 0.0  # this step's seconds
        self.t_prev = t
        self.epoch_steps.append(last)
        if k == self.PLAN_FROM:
            self.t_from = t
        if k == self.PLAN_AT and self.t_from is not None:
            self.step_s = (t - self.t_from) / (self.PLAN_AT - self.PLAN_FROM)
            self.plan(step, epoch)
        # stop now if one more step (and the validation an epoch's end puts before it) would
        # leave no time for the last validation; the step's time is the slower of the measured
        # and the last one, so a machine that slows down is caught within a step
        val = self.val_estimate()
        ahead = max(self.step_s or 0.0, last) + val + (val if step % self.steps_per_epoch == 0 else 0.0)
        if step < self.total and self.elapsed() + ahead > self.budget_s:
            self.total, self.stopped = step, True
        return step >= self.total

    def epoch_end(self, step: int, epoch: int) -> None:
        """Call at an epoch's end, before its validation: plan again from this epoch's steps
        (their mean, the first left out: it waits for the loader), or with ``cycle`` > 1 from
        the steps of the last ``cycle`` epochs (the epochs of a cycle cost differently)."""
        steps, self.epoch_steps = self.epoch_steps[1:], []
        self.cycle_steps = (self.cycle_steps + [steps])[-self.cycle:]
        if self.budget_s is None or self.stopped or step >= self.total or not steps:
            return
        pooled = [t for ep in self.cycle_steps for t in ep]
        self.step_s = sum(pooled) / len(pooled)
        self.plan(step, epoch)

    def validated(self, seconds: float) -> None:
        """Record one validation with its checkpoints (seconds), taken since the last step."""
        self.val_s = seconds
        if self.t_prev is not None:
            self.t_prev += seconds

    def plan(self, step: int, epoch: int) -> None:
        """Set ``total`` to the steps that fit once every validation still to come (this
        epoch's included) is reserved; a new length continues the phase from ``step``."""
        val = self.val_estimate() if self.val_items else self.SAVE_S
        total = self.nominal
        for _ in range(2):  # the validations still to come depend on the length, and it on them
            ends = max(1, math.ceil(total / self.steps_per_epoch) - epoch)
            total = plan_steps(self.nominal, step, self.elapsed(), self.step_s, self.budget_s, ends * val)
        if total <= step:  # no step fits: a stop (the learning rate ends short of 0, as at the hard stop)
            self.total, self.stopped = step, True
        elif total != self.total:
            self.s0, self.phi0 = step, self.phase(step)
            self.total = total
        self.planned = True

    def describe(self, when: str) -> str:
        """One line on the current length, for the log."""
        return (f"time budget {self.budget_s / 60:g} min: {self.total} of {self.nominal} steps fit "
                f"({self.step_s:.2f} s a step {when})")

    def agree(self, world: int, device) -> None:
        """Under DDP: every rank takes rank 0's length and phase (call on every rank)."""
        if world <= 1 or self.budget_s is None:
            return
        import torch

        t = torch.tensor([self.total, float(self.planned), float(self.stopped), self.s0, self.phi0],
                         dtype=torch.float64, device=device if getattr(device, "type", "cpu") == "cuda" else "cpu")
        torch.distributed.broadcast(t, 0)
        self.total, self.planned, self.stopped, self.s0, self.phi0 = \
            int(t[0]), bool(t[1]), bool(t[2]), int(t[3]), float(t[4])

    def state(self) -> dict:
        """Plain values for the checkpoint (train.model.save_checkpoint's ``plan``)."""
        return {"budget_s": self.budget_s, "total_steps": self.total, "s0": self.s0, "phi0": self.phi0,
                "spent_s": self.elapsed(), "step_s": self.step_s, "val_s": self.val_s, "planned": self.planned,
                "stopped": self.stopped}
