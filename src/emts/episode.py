"""One episode's outcome record and the bookkeeping that fills it, shared by every episode loop:
self-play (``emts.training.selfplay``), the periodic greedy evaluation (``emts.training.evaluator``)
and ``emts evaluate`` (``emts.evaluation.evaluate.run_episode``).

``EpisodeTally`` is the one place that reads an episode's progress and outcome out of an env's
``info`` (``speed_kmh``, ``success``, ``route_completion``, ``crash``, ``out_of_road``,
``timeout``, ``task``, ``route_length_m``); each loop calls ``decide()`` before executing a
decision, ``add(reward, info, steps)`` after it, and ``result(info)`` at the end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple

STOPPED_KMH = 2.0  # below this the car counts as standing
OUTCOME_KEYS = ("success", "crash", "out_of_road", "timeout")


class EpisodeResult(NamedTuple):
    """The outcome of one episode (``emts evaluate --json`` writes these fields per episode)."""

    seed: int
    task: str
    success: bool
    route_completion: float
    crash: bool
    out_of_road: bool
    timeout: bool
    episode_return: float
    steps: int
    decisions: int
    mean_speed_kmh: float
    route_length_m: float = 0.0  # the route's length (what the time limit is computed from)
    stopped_decisions: int = 0  # decisions taken while standing (< STOPPED_KMH), the first one excluded
    worker_failure: bool = False  # the env's worker process died or hung: the episode was cut, its outcome unknown


@dataclass
class EpisodeTally:
    """A running episode: start with :meth:`start` on the reset info."""

    seed: int = 0
    task: str = ""
    route_length_m: float = 0.0
    episode_return: float = 0.0
    steps: int = 0
    decisions: int = 0
    speed_sum_kmh: float = 0.0  # speed x steps, for the mean
    stopped_decisions: int = 0
    speed_kmh: float = 0.0  # now

    @classmethod
    def start(cls, seed: int, info: Mapping) -> "EpisodeTally":
        return cls(seed=int(seed), task=str(info.get("task", "")), route_length_m=float(info.get("route_length_m", 0.0)),
                   speed_kmh=3.6 * float(info.get("speed_mps", 0.0)))

    def decide(self) -> None:
        """A decision is about to be executed (counted as standing if the car stands, the first excepted)."""
        self.decisions += 1
        self.stopped_decisions += int(self.decisions > 1 and self.speed_kmh < STOPPED_KMH)

    def add(self, reward: float, info: Mapping, steps: int = 1) -> None:
        """The decision's summed reward and the info after its ``steps`` env steps."""
        self.episode_return += float(reward)
        self.steps += int(steps)
        self.speed_kmh = float(info.get("speed_kmh", 3.6 * float(info.get("speed_mps", 0.0))))
        self.speed_sum_kmh += self.speed_kmh * int(steps)

    def result(self, info: Mapping, worker_failure: bool = False) -> EpisodeResult:
        """The record, with the outcome read from the last step's ``info``."""
        return EpisodeResult(self.seed, str(info.get("task", self.task)), bool(info.get("success", False)),
                             float(info.get("route_completion", 0.0)), bool(info.get("crash", False)),
                             bool(info.get("out_of_road", False)), bool(info.get("timeout", False)),
                             self.episode_return, self.steps, self.decisions, self.speed_sum_kmh / max(self.steps, 1),
                             self.route_length_m, self.stopped_decisions, bool(worker_failure))
