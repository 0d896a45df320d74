"""emts.load_agent: the docs/api.md example runs as written (an encoder agent and a search agent
over the shipped skill decoder and encoders, on MetaDrive's highway), a small agent trained here
on the toy task drives through act/explain, and bad input gets one-line errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from emts.errors import UserError

DOC = Path(__file__).resolve().parent.parent / "docs" / "api.md"
SPEC_IN_DOC = '"encoder:expert-aggressive"'


def doc_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert blocks, "docs/api.md has no python example"
    code = blocks[0]
    assert SPEC_IN_DOC in code and len(code.strip().splitlines()) <= 15
    return code


def untrained_highway_checkpoint(path: Path, simulations: int = 4, algo: str = "emts") -> Path:
    """A checkpoint for the highway with a freshly initialised network (EMTS: the shipped skill
    decoder and expert encoders), a real search, no training (seconds instead of minutes)."""
    from emts.config import from_dict, to_dict
    from emts.networks.muzero import MuZeroNet
    from emts.training import build
    from emts.training.config import TrainConfig
    from emts.training.presets import merge, preset_for

    cfg = from_dict(TrainConfig, merge(preset_for(algo, "highway"),
                                       {"algo": algo, "scenario": "highway", "search": {"num_simulations": simulations}}))
    net = MuZeroNet(build.build_parts(cfg).network_config)
    path.mkdir(parents=True, exist_ok=True)
    net.save(path / "model.safetensors")
    (path / "state.json").write_text(json.dumps({"config": to_dict(cfg), "counters": {"env_steps": 0}}))
    return path


def run_example(code: str) -> list[str]:
    """Run the example in a fresh interpreter. MetaDrive's view died rarely from SIGSEGV (-11)
    in CI, never reproduced here; its likeliest cause is gone (docs/journal/
    2026-12-23-segfault-in-the-view.md), and one death by a signal is still retried, with
    faulthandler and unbuffered output (-X faulthandler -u) showing where it died. An ordinary
    error or a second signal fails."""
    command = [sys.executable, "-X", "faulthandler", "-u", "-c", code]
    r = subprocess.run(command, capture_output=True, text=True, timeout=300)
    if r.returncode < 0:
        first = r
        r = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"signal {-first.returncode}, then rc {r.returncode}:\n{first.stderr[-2000:]}\n{r.stderr[-2000:]}"
        warnings.warn(f"the example died from signal {-first.returncode} once; stdout {first.stdout[-300:]!r}, "
                      f"stderr {first.stderr[-1500:]!r}")
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout.strip().splitlines()


@pytest.mark.parametrize("which", ["encoder", "search"])
def test_doc_example_runs_with_the_shipped_decoder_and_encoders(tmp_path, which):
    from emts.api import EXPLAIN_KEYS

    code = doc_example()
    if which == "search":
        code = code.replace(SPEC_IN_DOC, repr(str(untrained_highway_checkpoint(tmp_path / "ckpt"))))
    last = run_example(code)[-1]
    keys, completion = last.rsplit("]", 1)
    assert sorted(eval(keys + "]")) == sorted(EXPLAIN_KEYS)  # noqa: S307 (our own printed list)
    assert 0.0 <= float(completion) <= 1.0


def test_search_agent_explains_its_decision(tmp_path):
    """On the highway: children, visits and values of the root, three named expert proposals, and
    the returned skill is the chosen child decoded at the current speed."""
    import gymnasium as gym

    import emts

    agent = emts.load_agent(untrained_highway_checkpoint(tmp_path / "ckpt", simulations=6))
    env = gym.make("emts/highway-v0", time_limit=30)
    try:
        obs, info = env.reset(seed=100001)
        skill = agent.act(obs, info)
        ex = agent.explain()
    finally:
        env.close()
    k = len(ex["children"])
    assert skill.shape == (10, 2) and np.all(np.abs(skill) <= 1.0)
    assert ex["children"].shape == (k, 3) and ex["visits"].shape == (k,) and ex["values"].shape == (k,)
    assert ex["visits"].sum() == 6 and ex["visit_share"].sum() == pytest.approx(1.0)
    assert np.isnan(ex["values"][ex["visits"] == 0]).all() and np.isfinite(ex["values"][ex["visits"] > 0]).all()
    assert ex["visits"][ex["chosen"]] == ex["visits"].max()
    np.testing.assert_allclose(ex["latent"], ex["children"][ex["chosen"]])
    np.testing.assert_allclose(agent.skill_actions(ex["latent"][None], info["speed_mps"])[0], skill, atol=1e-6)
    assert [e["name"] for e in ex["experts"]] == ["expert-normal", "expert-aggressive", "expert-cruise"]
    for e in ex["experts"]:
        assert e["latent"].shape == (3,) and e["actions"].shape == (10, 2)
    # the recipe's 4 primitives fill the last slots; the others are draws from f or from an expert
    assert len(ex["sources"]) == k and ex["sources"][-4:] == ["primitive"] * 4
    assert set(ex["sources"][:-4]) <= {"network", "expert-normal", "expert-aggressive", "expert-cruise"}


def test_trained_toy_agent_in_a_plain_loop(tmp_path):
    """A toy EMTS run trained here (a few hundred steps) loads, drives the toy env through
    act/explain, and is reproducible under reset(seed)."""
    from emts.api import EXPLAIN_KEYS, load_agent
    from emts.config import from_dict
    from emts.training.config import TrainConfig
    from emts.training.presets import merge, preset_for
    from emts.training.toy import make_toy_env
    from emts.training.trainer import train

    cfg = from_dict(TrainConfig, merge(merge(preset_for("emts", "toy"), {"algo": "emts", "scenario": "toy",
                                                                         "log": {"progress": False}}),
                                       {"env_steps": 400, "eval": {"episodes": 1}}))
    train(cfg, tmp_path / "run")
    agent = load_agent(tmp_path / "run")
    env = make_toy_env(cfg.toy)
    obs, info = env.reset(seed=5)
    agent.reset(5)
    first = agent.act(obs, info)
    agent.reset(5)
    np.testing.assert_array_equal(agent.act(obs, info), first)
    done, decisions = False, 0
    while not done and decisions < 40:
        skill = agent.act(obs, info)
        ex = agent.explain()
        assert set(ex) == set(EXPLAIN_KEYS) and skill.shape == ex["actions"].shape == (skill.shape[0], 2)
        assert ex["visits"].sum() == cfg.search.num_simulations and len(ex["experts"]) == 3
        for a in skill:
            obs, _, term, trunc, info = env.step(a)
            if done := term or trunc:
                break
        decisions += 1
    assert done


def test_bad_specs_and_calls_are_one_line_errors(tmp_path):
    import emts
    from emts.api import PRETRAINED_DIR, load_agent

    for spec, words in [("no/such/run", "unknown agent"), ("pretrained:moon", "unknown pretrained agent"),
                        ("expert-aggressive", "built-in driver"), ("encoder:/no/such.safetensors", "not found")]:
        with pytest.raises(UserError, match=words) as e:
            load_agent(spec)
        assert "\n" not in str(e.value)
    if not (PRETRAINED_DIR / "highway").exists():
        with pytest.raises(UserError, match="no pretrained agent for highway"):
            emts.load_agent("pretrained:highway")
    agent = load_agent("encoder:expert-aggressive")
    with pytest.raises(UserError, match="after act"):
        agent.explain()
    obs = np.zeros((5, 84, 84), np.uint8)
    with pytest.raises(UserError, match="speed_mps"):
        agent.act(obs, {})
    with pytest.raises(UserError, match=r"\[5, 84, 84\]"):
        agent.act(np.zeros((1, 8, 8), np.uint8), {"speed_mps": 1.0})
    assert agent.act(obs, {"speed_mps": 3.0}).shape == (10, 2)
    bad = tmp_path / "ckpt"
    bad.mkdir()
    (bad / "state.json").write_text("{not json")
    with pytest.raises(UserError, match="corrupt"):
        load_agent(bad)


def test_import_emts_stays_light():
    """``import emts`` (and naming emts.load_agent) imports neither torch nor MetaDrive."""
    r = subprocess.run([sys.executable, "-c", "import sys, emts; assert callable(emts.load_agent); "
                        "print('torch' in sys.modules, 'metadrive' in sys.modules)"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False False"


def _shipped_agents() -> list[str]:
    from emts.api import PRETRAINED_DIR

    return sorted(p.name for p in PRETRAINED_DIR.iterdir() if (p / "model.safetensors").is_file()) \
        if PRETRAINED_DIR.is_dir() else []


@pytest.mark.parametrize("scenario", _shipped_agents() or [pytest.param("none", marks=pytest.mark.skip(
    reason="no agent ships in src/emts/assets/agents/ yet"))])
def test_every_shipped_agent_drives_through_the_cli(tmp_path, scenario):
    """`emts evaluate --scenario S --policy pretrained:S` from the installed package, on the
    protocol the agent trained on, a short real episode with its search."""
    state = json.loads((Path(__file__).resolve().parents[1] / "src" / "emts" / "assets" / "agents" / scenario
                        / "state.json").read_text())
    protocol = state["config"]["env"]["protocol"]
    r = subprocess.run([sys.executable, "-m", "emts.cli", "evaluate", "--scenario", scenario, "--policy",
                        f"pretrained:{scenario}", "--episodes", "1", "--env.protocol", protocol,
                        "--env.time_limit", "30", "--json", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["episodes"] == 1 and out["policy"] == f"pretrained:{scenario}" and out["env_steps"] > 0
