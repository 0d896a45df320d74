import json
import subprocess
import sys

import pytest

from emts.envs.config import EnvConfig
from emts.evaluation.evaluate import EpisodeResult
from emts.evaluation.limits import limit_table, markdown, successes_within


def episode(success=True, steps=360, route=200.0, crash=False):
    return EpisodeResult(seed=0, task="straight", success=success, route_completion=1.0 if success else 0.5,
                         crash=crash, out_of_road=False, timeout=False, episode_return=0.0, steps=steps,
                         decisions=steps // 10, mean_speed_kmh=0.0, route_length_m=route)


@pytest.mark.parametrize("steps, kmh, counted", [
    (360, 20.0, True),    # 200 m at 20 km/h = 36.0 s = 360 steps: exactly on the limit
    (361, 20.0, False),
    (288, 25.0, True),    # 200 m / (25 / 3.6 m/s) = 28.8 s
    (289, 25.0, False),
])
def test_success_counts_against_route_over_mean_speed(steps, kmh, counted):
    assert successes_within([episode(steps=steps)], EnvConfig(time_limit=3000), kmh) == int(counted)


def test_limit_table_ignores_failures_and_falls_with_the_limit():
    results = {"a": [episode(steps=300), episode(steps=500), episode(success=False, crash=True, steps=100)]}
    table = limit_table(results, EnvConfig(time_limit=3000), [10.0, 20.0, 25.0])
    row = table["a"]
    assert row["episodes"] == 3 and row["finished"] == 2 and row["crash"] == 1
    # 10 km/h allows 720 steps (both finishes), 20 km/h 360 (one), 25 km/h 288 (none)
    assert row["success_at_kmh"] == {"10": pytest.approx(2 / 3), "20": pytest.approx(1 / 3), "25": 0.0}
    assert "| a | 2/3 | 0.67 | 0.33 | 0.00 |" in markdown(table, [10.0, 20.0, 25.0])


def run(*args):
    return subprocess.run([sys.executable, "-m", "emts.cli", *args], capture_output=True, text=True, timeout=300)


def test_limits_command_real_episode(tmp_path):
    r = run("limits", "--scenario", "highway", "--policies", "constant", "--episodes", "1", "--max-steps", "40",
            "--kmh", "20", "25", "--workers", "1", "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    row = out["table"]["constant"]
    assert row["episodes"] == 1 and set(row["success_at_kmh"]) == {"20", "25"}
    saved = json.loads((tmp_path / "limits.json").read_text())
    (ep,) = saved["episodes"]["constant"]
    assert ep["steps"] <= 40 and 100.0 < ep["route_length_m"] < 1000.0  # the highway route is about 270 m
    assert (tmp_path / "limits.md").read_text().startswith("| policy |")


@pytest.mark.parametrize("args, needle", [
    (["--kmh", "0"], "--kmh"),
    (["--max-steps", "0"], "--max-steps"),
    (["--policies", "idm", "teleport"], "unknown policy"),
])
def test_limits_rejects_bad_input(args, needle):
    r = run("limits", "--scenario", "highway", *args)
    assert r.returncode != 0 and needle in r.stderr and "Traceback" not in r.stderr


class _ScriptedEnv:
    """Speeds after each step follow a script; the episode ends after the last one."""

    def __init__(self, speeds_kmh):
        self.speeds = list(speeds_kmh)

    def reset(self, seed=None):
        self.t = 0
        return 0, {"speed_mps": 0.0, "route_length_m": 250.0}

    def step(self, action):
        v = self.speeds[self.t]
        self.t += 1
        done = self.t == len(self.speeds)
        info = {"speed_kmh": v, "task": "straight", "success": False, "route_completion": 0.1, "crash": False,
                "out_of_road": False, "timeout": done}
        return 0, 0.0, False, done, info


class _OneStepAgent:
    def reset(self, env, seed):
        pass

    def act(self, obs, env):
        return [0.0, 0.0]


def test_stopped_decisions_count_standing_starts_after_the_first():
    from emts.evaluation.evaluate import run_episode, summarize

    r = run_episode(_ScriptedEnv([0.0, 1.5, 10.0, 0.0, 30.0]), _OneStepAgent(), seed=0)
    # decisions 2-5 start at 0.0, 1.5, 10.0 and 0.0 km/h: three of them standing
    assert r.decisions == 5 and r.stopped_decisions == 3 and r.route_length_m == 250.0
    assert summarize([r, r], 1.0)["stopped_share"] == pytest.approx(6 / 8)


@pytest.mark.parametrize("speed, gap, stall", [
    (0.0, None, True), (1.0, 25.0, True), (1.0, 15.0, False), (5.0, None, False),
])
def test_a_stall_is_standing_with_a_free_road(speed, gap, stall):
    from emts.evaluation.trace import Decision, is_stall

    assert is_stall(Decision(speed, gap, None, 0.0, 0.0)) == stall


def test_trace_command_real_episode(tmp_path):
    r = run("trace", "--scenario", "highway", "--policy", "constant", "--episodes", "1", "--env.time_limit", "30",
            "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 1 and summary["ends"]["timeout"] == 1 and summary["decisions"] == 30
    (ep,) = json.loads((tmp_path / "trace.json").read_text())["episodes"]
    speeds = [d["speed_kmh"] for d in ep["decisions"]]
    assert speeds[0] < 1.0 and speeds[-1] > speeds[0] + 5  # half throttle from standstill accelerates
    assert all(d["throttle"] == pytest.approx(0.5) for d in ep["decisions"])


def test_trace_summary_counts_what_limits_an_experts_speed():
    """Hand-built decisions: limited_by shares and standing-by-limit shares over the 4 labelled ones."""
    from emts.evaluation.trace import Decision, summarize_traces

    ds = [Decision(0.0, 5.0, 0.0, 0.0, 0.0, None, "front"), Decision(0.5, None, None, 0.0, 0.0, None, "conflict"),
          Decision(20.0, None, None, 0.5, 0.0, None, "free"), Decision(10.0, 8.0, 9.0, 0.1, 0.0, None, "front"),
          Decision(0.0, None, None, 0.0, 0.0)]  # unlabelled (not a styled expert): not counted
    s = summarize_traces([{"end": "timeout", "decisions": [d._asdict() for d in ds]}])
    assert s["limited_by_share"] == {"conflict": 0.25, "free": 0.25, "front": 0.5}
    assert s["standing_by_share"] == {"conflict": 0.25, "free": 0.0, "front": 0.25}
    assert "limited_by_share" not in summarize_traces([{"end": "timeout", "decisions": [ds[-1]._asdict()]}])


def test_trace_of_a_styled_expert_names_its_speed_limit(tmp_path):
    r = run("trace", "--scenario", "highway", "--policy", "expert-normal", "--episodes", "1", "--env.time_limit", "30",
            "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    (ep,) = json.loads((tmp_path / "trace.json").read_text())["episodes"]
    assert all(d["limited_by"].split("+")[0] in {"free", "front", "cut-in", "conflict"} for d in ep["decisions"])
    assert sum(summary["limited_by_share"].values()) == pytest.approx(1.0)


def test_source_names_label_every_child():
    import numpy as np

    from emts.search.emts_root import NETWORK_SOURCE, PRIMITIVE_SOURCE, source_names

    src = np.array([0, 1, NETWORK_SOURCE, 2, PRIMITIVE_SOURCE])
    assert source_names(src, ["a", "b", "c"]) == ["a", "b", "network", "c", "primitive"]


def test_trace_of_an_emts_agent_says_where_each_child_came_from(tmp_path):
    """A real EMTS search (untrained network, shipped decoder and encoders) for 3 decisions on the
    highway: every decision names its child's source, and the summary's shares add up to 1."""
    from test_api import untrained_highway_checkpoint

    ckpt = untrained_highway_checkpoint(tmp_path / "ckpt", simulations=4)
    r = run("trace", "--scenario", "highway", "--policy", str(ckpt), "--episodes", "1", "--env.time_limit", "30",
            "--json", "--out", str(tmp_path / "trace"))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    (ep,) = json.loads((tmp_path / "trace" / "trace.json").read_text())["episodes"]
    names = {"network", "primitive", "expert-normal", "expert-aggressive", "expert-cruise"}
    assert ep["decisions"] and all(d["source"] in names for d in ep["decisions"])
    shares = summary["chosen_source_share"]
    assert set(shares) <= names and sum(shares.values()) == pytest.approx(1.0)
