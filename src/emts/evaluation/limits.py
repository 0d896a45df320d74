"""``emts limits``: which time limit is the paper's "strict passing limit"?

Each driver drives the held-out seeds with no effective time limit; an episode that reaches the
destination in ``steps`` steps would have succeeded under every limit of at least ``steps``. So
one set of episodes answers "success at limit L" for every L at once, with the same rule the
environment applies (:meth:`emts.envs.config.EnvConfig.max_steps`, a minimum mean speed over the
route). The paper wants a limit at which a car that only follows traffic times out while one
that overtakes gets through. Under the paper protocol the rule is the authors' (``int(route /
speed) + 1`` decisions of 1 s), with the speed in km/h; its own limit is ``avg_speed_mps * 3.6``
(18 / 23.4 / 14.4 km/h), which :func:`protocol_speed_kmh` gives.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

from emts.envs.config import EnvConfig
from emts.evaluation.evaluate import EpisodeResult


def successes_within(results: Sequence[EpisodeResult], cfg: EnvConfig, min_mean_speed_kmh: float) -> int:
    """Episodes that reached the destination within the protocol's limit at ``min_mean_speed_kmh``."""
    at = replace(cfg, time_limit=None, min_mean_speed_kmh=None)
    return sum(1 for r in results if r.success and r.steps <= at.max_steps_at(r.route_length_m, float(min_mean_speed_kmh)))


def protocol_speed_kmh(cfg: EnvConfig) -> float:
    """The speed of the protocol's own time limit (what the env enforces without overrides)."""
    spec = cfg.spec
    if cfg.min_mean_speed_kmh is not None:
        return float(cfg.min_mean_speed_kmh)
    return float(spec.avg_speed_mps * 3.6) if spec.time_limit == "decisions" else float(spec.min_mean_speed_kmh)


def limit_table(results_by_policy: dict[str, Sequence[EpisodeResult]], cfg: EnvConfig,
                speeds_kmh: Sequence[float]) -> dict:
    """{policy: {"episodes", "finished", "crash", "out_of_road", "success_at_kmh": {L: rate}}}."""
    table = {}
    for policy, results in results_by_policy.items():
        n = len(results)
        table[policy] = {
            "episodes": n,
            "finished": sum(bool(r.success) for r in results),
            "crash": sum(bool(r.crash) for r in results),
            "out_of_road": sum(bool(r.out_of_road) for r in results),
            "success_at_kmh": {f"{s:g}": successes_within(results, cfg, s) / max(n, 1) for s in speeds_kmh},
        }
    return table


def markdown(table: dict, speeds_kmh: Sequence[float]) -> str:
    head = "| policy | finished (no limit) | " + " | ".join(f"{s:g} km/h" for s in speeds_kmh) + " |"
    lines = [head, "| --- | --- | " + " | ".join("---" for _ in speeds_kmh) + " |"]
    for policy, row in table.items():
        cells = " | ".join(f"{row['success_at_kmh'][f'{s:g}']:.2f}" for s in speeds_kmh)
        lines.append(f"| {policy} | {row['finished']}/{row['episodes']} | {cells} |")
    return "\n".join(lines)
