"""Scalar schedules over environment steps (prior boost gamma, root mixing alpha, temperature).

Schedules are functions of the *absolute* environment-step counter, not of the fraction of the
run, so a resumed run (even with a new ``--env-steps`` budget) continues from the same values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from emts.config import param
from emts.errors import UserError

KINDS = ("constant", "linear", "exponential", "step")


@dataclass(frozen=True)
class Schedule:
    """``value(env_steps)``: from ``start`` towards ``end``.

    * ``constant``: always ``start``;
    * ``linear``: straight line from ``start`` (step 0) to ``end`` (step ``decay_steps``), then ``end``;
    * ``exponential``: ``end + (start - end) * 0.5 ** (steps / half_life_steps)``;
    * ``step``: ``start`` before ``decay_steps``, ``end`` after (MuZero's temperature drops).
    """

    kind: str = param("linear", "shape of the schedule", choices=KINDS)
    start: float = param(1.0, "value at env step 0", low=0.0)
    end: float = param(0.0, "value it decays to", low=0.0)
    decay_steps: int = param(500_000, "env steps to reach `end` (linear) or to switch (step)", low=1)
    half_life_steps: int = param(100_000, "env steps per halving of (value - end) (exponential)", low=1)

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise UserError(f"schedule kind {self.kind!r} is not one of {list(KINDS)}")

    def value(self, env_steps: int) -> float:
        t = max(int(env_steps), 0)
        if self.kind == "constant":
            return float(self.start)
        if self.kind == "linear":
            frac = min(t / self.decay_steps, 1.0)
            return float(self.start + (self.end - self.start) * frac)
        if self.kind == "exponential":
            return float(self.end + (self.start - self.end) * math.pow(0.5, t / self.half_life_steps))
        return float(self.start if t < self.decay_steps else self.end)


def constant(v: float) -> Schedule:
    return Schedule(kind="constant", start=v, end=v)
