"""Configuration of the driving scenarios and their reward."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from emts.config import param
from emts.envs.protocols import MAP_SETS, PROTOCOLS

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
    protocol: str = param("strict", "scenario protocol: strict (emts's: 3 lanes, held-out maps, stock traffic) or paper "
                          "(the authors' configuration, docs/scenarios.md)", choices=PROTOCOLS)
    maps: Optional[str] = param(None, "map set of the evaluation seeds under the paper protocol: paper (the ten training "
                                "maps) or heldout (maps never trained on); default: the protocol's (paper: paper, strict: heldout)",
                                choices=MAP_SETS)
    traffic_density: Optional[float] = param(None, "traffic density (default: the protocol's; 0.3 highway/roundabout, 0.45 intersection)", low=0.0, high=1.0)
    time_limit: Optional[int] = param(None, "fixed steps of 0.1 s before a timeout (default: set by min_mean_speed_kmh)", low=10, high=100000)
    min_mean_speed_kmh: Optional[float] = param(None, "time limit = route length / this speed (default per scenario, see README)", low=1.0, high=200.0)
    lanes: Optional[int] = param(None, "lanes per direction on every map (default: the protocol's: 3 strict, 4-6 drawn per map paper)", low=1, high=6)
    clear_stuck_traffic_s: Optional[float] = param(None, "take a traffic car off the road once it has collided and then "
                                                   "stood below 2 km/h for this many seconds (default: never, as in MetaDrive; "
                                                   "protocols with emts's traffic manager only; docs/scenarios.md)", low=0.1, high=3600.0)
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
        spec = self.spec  # an unregistered (scenario, protocol) is a one-line error
        if self.clear_stuck_traffic_s is not None and not spec.traffic.emts_manager:
            raise UserError(f"config key 'env.clear_stuck_traffic_s': the {self.protocol} {self.scenario} runs MetaDrive's "
                            "stock traffic manager, which cannot clear cars; use the paper protocol or leave it unset")
        if self.maps is not None and spec.train_maps is None and self.maps != "heldout":
            raise UserError(f"config key 'env.maps': the {self.protocol} protocol has no fixed map set; every "
                            "evaluation seed is a held-out map (use env.maps=heldout or leave it unset)")

    @property
    def spec(self):
        """The scenario record (:mod:`emts.envs.protocols`) this config runs."""
        from emts.envs.protocols import scenario_spec

        return scenario_spec(self.scenario, self.protocol)

    @property
    def map_set(self) -> str:
        """Map set of the evaluation seeds: "paper" or "heldout"."""
        return self.maps or self.spec.default_maps

    def map_seed(self, seed: int) -> int:
        """The MetaDrive map seed of episode ``seed``. Strict: the seed itself (every seed its own map).
        Paper: training seeds cycle over the ten paper maps; evaluation seeds over env.maps's set."""
        spec = self.spec
        if spec.train_maps is None:
            return seed
        if seed < self.eval_seed_start:
            return spec.train_maps.seed_of(seed)
        maps = spec.heldout_maps if self.map_set == "heldout" else spec.train_maps
        return maps.seed_of(seed - self.eval_seed_start)

    @property
    def lane_range(self) -> tuple[int, int]:
        return (self.lanes, self.lanes) if self.lanes is not None else self.spec.lanes

    @property
    def density(self) -> float:
        if self.traffic_density is not None:
            return self.traffic_density
        return self.spec.density

    def max_steps(self, route_length_m: float) -> int:
        """Steps of 0.1 s allowed for a route of ``route_length_m`` metres: ``time_limit`` if set,
        else route / ``min_mean_speed_kmh`` if set, else the protocol's rule (strict: route / its
        minimum mean speed; paper: ``int(route / avg_speed) + 1`` decisions of ``decision_steps``)."""
        if self.time_limit is not None:
            return self.time_limit
        spec = self.spec
        if self.min_mean_speed_kmh is None and spec.time_limit == "decisions":
            return decision_limit_steps(route_length_m, spec.avg_speed_mps, spec.decision_steps)
        speed = self.min_mean_speed_kmh or spec.min_mean_speed_kmh
        return int(round(route_length_m / (speed / 3.6) / 0.1))

    def max_steps_at(self, route_length_m: float, speed_kmh: float) -> int:
        """The protocol's limit rule with its speed replaced by ``speed_kmh`` (for ``emts limits``)."""
        spec = self.spec
        if spec.time_limit == "decisions":
            return decision_limit_steps(route_length_m, speed_kmh / 3.6, spec.decision_steps)
        return int(round(route_length_m / (speed_kmh / 3.6) / 0.1))


def decision_limit_steps(route_length_m: float, avg_speed_mps: float, decision_steps: int = 10) -> int:
    """The authors' limit: ``int(route / avg_speed) + 1`` decisions, in steps of 0.1 s."""
    return (int(route_length_m / avg_speed_mps) + 1) * decision_steps


# The strict protocol's minimum mean speeds (kept for callers; the record is emts.envs.protocols).
DEFAULT_MIN_MEAN_SPEED_KMH = {"highway": 25.0, "roundabout": 28.0, "intersection": 10.0}
