"""Configuration of the driving scenarios and their reward."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from emts.config import param

SCENARIOS = ("highway", "roundabout", "intersection")
INTERSECTION_TASKS = ("straight", "left", "right", "uturn")


@dataclass(frozen=True)
class RewardConfig:
    """r_t = c1 R_driving + c2 R_speed + c3 R_jerk + c4 R_termination (paper eq. 9)."""

    c1: float = param(1.0, "weight of R_driving: metres of progress along the route this step", low=0.0)
    c2: float = param(0.1, "weight of R_speed: speed / max_speed_kmh, in [0, 1]", low=0.0)
    c3: float = param(0.2, "weight of R_jerk: -|a_t - a_{t-1}|^2 / 8, in [-1, 0]", low=0.0)
    c4: float = param(10.0, "weight of R_termination (sparse; values below)", low=0.0)
    success: float = param(1.0, "R_termination on reaching the destination", low=-10.0, high=10.0)
    crash: float = param(-1.0, "R_termination on a collision", low=-10.0, high=10.0)
    out_of_road: float = param(-1.0, "R_termination on leaving the road", low=-10.0, high=10.0)
    timeout: float = param(-1.0, "R_termination when the time limit runs out", low=-10.0, high=10.0)
    max_speed_kmh: float = param(80.0, "speed that earns the full R_speed", low=1.0)


@dataclass(frozen=True)
class EnvConfig:
    """One MetaDrive scenario of the paper, with its seeds and time limit."""

    scenario: str = param("highway", "which scenario", choices=SCENARIOS)
    traffic_density: Optional[float] = param(None, "traffic density (default: 0.3 highway/roundabout, 0.45 intersection)", low=0.0, high=1.0)
    time_limit: Optional[int] = param(None, "fixed steps of 0.1 s before a timeout (default: set by min_mean_speed_kmh)", low=10, high=100000)
    min_mean_speed_kmh: Optional[float] = param(None, "time limit = route length / this speed (default per scenario, see README)", low=1.0, high=200.0)
    lanes: int = param(3, "lanes per direction", low=1, high=5)
    train_seeds: int = param(10000, "training scenarios are seeds [0, train_seeds)", low=1)
    eval_seed_start: int = param(100000, "first held-out evaluation seed (never used in training)", low=0)
    eval_seeds: int = param(1000, "number of held-out evaluation seeds", low=1)
    intersection_tasks: tuple[str, ...] = param(None, "intersection tasks drawn per seed", choices=None,
                                                default_factory=lambda: INTERSECTION_TASKS)
    reward: RewardConfig = param(None, "reward coefficients", default_factory=RewardConfig)

    def validate(self) -> None:
        from emts.errors import UserError

        bad = [t for t in self.intersection_tasks if t not in INTERSECTION_TASKS]
        if bad or not self.intersection_tasks:
            raise UserError(f"config key 'env.intersection_tasks': {bad or '[]'} is not a non-empty subset of {list(INTERSECTION_TASKS)}")
        if self.eval_seed_start < self.train_seeds:
            raise UserError("config key 'env.eval_seed_start' must be >= env.train_seeds so evaluation seeds stay held out")

    @property
    def density(self) -> float:
        if self.traffic_density is not None:
            return self.traffic_density
        return 0.45 if self.scenario == "intersection" else 0.3

    def max_steps(self, route_length_m: float) -> int:
        """Steps of 0.1 s allowed for a route of ``route_length_m`` metres."""
        if self.time_limit is not None:
            return self.time_limit
        speed = self.min_mean_speed_kmh or DEFAULT_MIN_MEAN_SPEED_KMH[self.scenario]
        return int(round(route_length_m / (speed / 3.6) / 0.1))


# The "strict passing limit" of the paper: the route must be driven at this mean speed or the
# episode times out. Measured (README, "Time limits"): IDM traffic at density 0.3 moves at
# 13-20 km/h on the highway and ~24 km/h in the roundabout, so following it times out; the
# intersection has no strict limit (about three times the time an unhindered car needs).
DEFAULT_MIN_MEAN_SPEED_KMH = {"highway": 25.0, "roundabout": 28.0, "intersection": 10.0}
