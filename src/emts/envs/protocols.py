"""One record per scenario and protocol: everything that defines a driving task, in one place.

Two protocols ship:

* ``strict`` (the default, what emts always ran): 3 lanes, MetaDrive's own trigger traffic
  (stock IDM, about 30 km/h), one map per seed with held-out evaluation maps, a minimum mean
  speed as the time limit, the paper's reward form with emts's coefficients.
* ``paper``: the scenarios as the authors' public configuration builds them (REFERENCE.md §2b):
  the maps ``SSSSSSSSSS`` / ``OSOS`` / ``SXSX`` with 4-6 lanes of 3-4 m per map, slow traffic
  released at reset on the blocks near the start (trigger traffic at the intersection), ten
  training maps, the time limit ``int(route / avg_speed) + 1`` decisions of 1 s, the authors'
  reward terms. Evaluation reports the ten paper maps and a held-out set drawn the same way.

``docs/scenarios.md`` lists the facts and the measured differences from the authors' setup.
Other scenarios (a toy task, a variant) join with :func:`register_scenario`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from emts.errors import UserError

PROTOCOLS = ("strict", "paper")
MAP_SETS = ("paper", "heldout")


@dataclass(frozen=True)
class MapSet:
    """MetaDrive map seeds ``[start, start + count)``; an episode seed picks one of them."""

    start: int
    count: int

    def seed_of(self, index: int) -> int:
        return self.start + index % self.count

    @property
    def seeds(self) -> range:
        return range(self.start, self.start + self.count)


@dataclass(frozen=True)
class TrafficSpec:
    """How the other cars are placed and driven.

    ``released``: vehicles on the blocks whose lanes start within ``release_range_m`` of the ego's
    spawn, all moving from the first step, each driven by an IDM whose target speed is
    ``speed_kmh`` plus a lane offset of up to ``+-speed_spread_kmh`` (left lane fastest).
    ``trigger``: MetaDrive's trigger mode (each block's cars start when the ego enters the block
    before it) with the stock IDM (about 30 km/h). ``None`` speeds mean MetaDrive's own IDM.
    """

    mode: str  # "released" or "trigger"
    density: float
    block_density_offset: tuple[tuple[str, float], ...] = ()  # (block ID, added density), e.g. (("X", -0.1),)
    speed_kmh: Optional[float] = None
    speed_spread_kmh: float = 0.0
    release_range_m: Optional[float] = None
    lane_change_every_steps: Optional[int] = None  # IDM lane-change timer (MetaDrive: 50); larger = rarer
    emts_manager: bool = False  # False: MetaDrive's stock traffic manager, bit for bit


@dataclass(frozen=True)
class PaperRewardSpec:
    """The authors' reward terms (REFERENCE.md §2b); per-decision amounts, a decision is 1 s."""

    driving_per_m: float = 0.2
    lateral_weight: float = 0.5  # lateral factor clip(1 - w * |offset| / lane width, 0, 1)
    heading_per_rad: float = 0.15
    jerk_weight: float = 0.6
    jerk_threshold: float = 15.0
    jerk_scale: float = 45.0
    slow_penalty: float = 0.04
    slow_margin_mps: float = 2.0  # penalty below avg_speed - this
    speed_bonus_per_mps: float = 0.0  # the roundabout: 0.05 / 10 per m/s
    broken_line: float = 0.0  # per decision that ends on a broken line (highway, intersection: -0.4)
    success: float = 10.0
    success_per_decision_left: float = 0.4
    crash: float = -4.0
    out_of_road: float = -5.0
    timeout: float = -5.0


@dataclass(frozen=True)
class ScenarioSpec:
    """A scenario under a protocol; see the module docstring."""

    scenario: str
    protocol: str
    block_sequence: str  # MetaDrive block IDs after the first block
    lanes: tuple[int, int]  # (min, max) lanes per direction, drawn per map; (3, 3) is fixed
    lane_width_m: tuple[float, float]  # (min, max), drawn per map
    traffic: TrafficSpec
    time_limit: str  # "min_mean_speed": route / min_mean_speed_kmh; "decisions": (int(route / avg) + 1) decisions
    avg_speed_mps: Optional[float] = None  # the "decisions" rule's average speed
    min_mean_speed_kmh: Optional[float] = None  # the "min_mean_speed" rule's speed
    decision_steps: int = 10  # steps of 0.1 s per decision (one skill)
    reward: str = "emts"  # "emts": RewardConfig (paper eq. 9); "paper": PaperRewardSpec
    paper_reward: PaperRewardSpec = field(default_factory=PaperRewardSpec)
    train_maps: Optional[MapSet] = None  # None: every seed is its own map (strict)
    heldout_maps: Optional[MapSet] = None
    default_maps: str = "heldout"  # map set of the evaluation seeds unless env.maps says otherwise
    start_lane: Optional[int] = None  # None: MetaDrive draws the spawn lane per seed
    goal: str = "a random exit of the last block"
    intersection_tasks: tuple[str, ...] = ()
    uturn_share: Optional[float] = None  # None: tasks cycle with the seed (strict)
    uturn_extra_m: float = 0.0  # added to a U-turn route's length for the time limit (the authors: 35 m)

    @property
    def map_seeds_needed(self) -> int:
        """MetaDrive ``num_scenarios`` that covers every map seed of the record (start seed 0)."""
        sets = [m for m in (self.train_maps, self.heldout_maps) if m is not None]
        return max(m.start + m.count for m in sets) if sets else 0

    @property
    def density(self) -> float:
        return self.traffic.density


_REGISTRY: dict[tuple[str, str], ScenarioSpec] = {}


def register_scenario(spec: ScenarioSpec, replace: bool = False) -> ScenarioSpec:
    """Add a record (a toy task, a variant); ``replace`` to overwrite an existing key."""
    key = (spec.scenario, spec.protocol)
    if key in _REGISTRY and not replace:
        raise ValueError(f"scenario {key} is already registered")
    _REGISTRY[key] = spec
    return spec


def scenario_spec(scenario: str, protocol: str = "strict") -> ScenarioSpec:
    spec = _REGISTRY.get((scenario, protocol))
    if spec is None:
        known = sorted({p for (s, p) in _REGISTRY if s == scenario})
        if not known:
            raise UserError(f"unknown scenario {scenario!r}; choose one of: {', '.join(sorted({s for s, _ in _REGISTRY}))}")
        raise UserError(f"scenario {scenario!r} has no protocol {protocol!r}; choose one of: {', '.join(known)}")
    return spec


def registered() -> list[ScenarioSpec]:
    return list(_REGISTRY.values())


# -- strict: what emts ran before protocols existed ---------------------------------------------
# The "strict passing limit": IDM traffic at density 0.3 moves at 13-20 km/h on the highway and
# ~24 km/h in the roundabout, so following it times out; the intersection limit is loose.
_STRICT = dict(protocol="strict", lanes=(3, 3), lane_width_m=(3.5, 3.5), time_limit="min_mean_speed",
               reward="emts", intersection_tasks=("straight", "left", "right", "uturn"))
register_scenario(ScenarioSpec(scenario="highway", block_sequence="SSSS", min_mean_speed_kmh=25.0,
                               traffic=TrafficSpec("trigger", 0.3), **_STRICT))
register_scenario(ScenarioSpec(scenario="roundabout", block_sequence="O", min_mean_speed_kmh=28.0,
                               traffic=TrafficSpec("trigger", 0.3), **_STRICT))
register_scenario(ScenarioSpec(scenario="intersection", block_sequence="X", min_mean_speed_kmh=10.0,
                               traffic=TrafficSpec("trigger", 0.45), **_STRICT))

# -- paper: the authors' public configuration (REFERENCE.md §2b) --------------------------------
_PAPER_MAPS = MapSet(0, 10)  # seeds 0-9, shared by training and the paper's evaluation
_HELDOUT_MAPS = MapSet(1000, 100)  # drawn the same way, never trained on
_LESS_ON_JUNCTIONS = (("O", -0.1), ("X", -0.1))
_SLOW = dict(speed_kmh=18.0, speed_spread_kmh=2.0, release_range_m=300.0, lane_change_every_steps=200,
             block_density_offset=_LESS_ON_JUNCTIONS, emts_manager=True)
_PAPER = dict(protocol="paper", lanes=(4, 6), lane_width_m=(3.0, 4.0), time_limit="decisions", reward="paper",
              train_maps=_PAPER_MAPS, heldout_maps=_HELDOUT_MAPS, default_maps="paper", start_lane=2)
register_scenario(ScenarioSpec(scenario="highway", block_sequence="SSSSSSSSSS", avg_speed_mps=5.0,
                               traffic=TrafficSpec("released", 0.3, **_SLOW),
                               paper_reward=PaperRewardSpec(broken_line=-0.4), **_PAPER))
register_scenario(ScenarioSpec(scenario="roundabout", block_sequence="OSOS", avg_speed_mps=6.5,
                               traffic=TrafficSpec("released", 0.3, **_SLOW),
                               paper_reward=PaperRewardSpec(speed_bonus_per_mps=0.005), **_PAPER))
register_scenario(ScenarioSpec(scenario="intersection", block_sequence="SXSX", avg_speed_mps=4.0,
                               traffic=TrafficSpec("trigger", 0.45, block_density_offset=_LESS_ON_JUNCTIONS,
                                                   emts_manager=True),
                               paper_reward=PaperRewardSpec(broken_line=-0.4),
                               intersection_tasks=("straight", "left", "right", "uturn"), uturn_share=4 / 12,
                               uturn_extra_m=35.0,
                               **_PAPER))
