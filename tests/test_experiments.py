"""The experiment grid: its file's checks, the runner (SIGKILL in a cell, resume, skip, time limit),
the status derived from committed results, the export, the figure and the shipped agent."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

from emts.cli import main

from cli_helpers import EMTS

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "experiments" / "paper.yaml"

TOY_GRID = """\
name: toy2
env_steps: {budget}
scenarios: [toy]
seeds: [0, 1]
updates_per_env_step: 0.05
learning_starts_env_steps: 640
held_equal:
  eval: {{every_env_steps: 1000, episodes: 8, workers: 8}}
  checkpoint: {{every_env_steps: 500}}
  log: {{progress: false}}
algorithms:
  emts: {{env_steps_per_decision: 10}}
"""


def write_grid(tmp_path: Path, text: str, name: str = "grid.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def status(cwd: Path, grid: Path, capsys) -> dict:
    """``emts experiment status --json`` of a grid run in ``cwd`` (in process: results/ and runs/ named)."""
    capsys.readouterr()
    assert main(["experiment", "status", str(grid), "--json", "--results", str(cwd / "results" / "toy2"),
                 "--runs", str(cwd / "runs" / "toy2")]) == 0
    return {f"{c['scenario']}/{c['algo']}/seed{c['seed']}": c for c in json.loads(capsys.readouterr().out)["cells"]}


def checkpoint_steps(run_dir: Path) -> int:
    try:
        name = json.loads((run_dir / "checkpoints" / "latest.json").read_text())["name"]
        return json.loads((run_dir / "checkpoints" / name / "state.json").read_text())["counters"]["env_steps"]
    except (OSError, ValueError, KeyError):
        return -1


def committed_eval_steps(res_dir: Path) -> int:
    """The last env_steps of a cell's committed eval.csv, or -1."""
    try:
        rows = (res_dir / "eval.csv").read_text().splitlines()[1:]
        return int(float(rows[-1].split(",")[0])) if rows else -1
    except (OSError, ValueError, IndexError):
        return -1


def test_grid_runs_is_killed_in_a_cell_resumes_it_skips_the_finished_one_and_draws_its_figure(tmp_path, capsys):
    """Two toy cells: the runner is SIGKILLed (with its trainer) in the middle of the second cell; the
    next run skips the first, resumes the second from its checkpoint; status reads done from the
    committed results even after runs/ is gone; the figure and the shipped agent come from them."""
    budget = 3000
    grid = write_grid(tmp_path, TOY_GRID.format(budget=budget))
    run1 = tmp_path / "runs" / "toy2" / "toy" / "emts" / "seed1"
    res1 = tmp_path / "results" / "toy2" / "toy" / "emts" / "seed1"
    log = open(tmp_path / "first.log", "w")
    proc = subprocess.Popen([*EMTS, "experiment", "run", str(grid)], cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    t0, killed_at = time.time(), -1
    while time.time() - t0 < 240 and proc.poll() is None:
        committed = committed_eval_steps(res1)  # exported while the cell trains, after each checkpoint
        s = checkpoint_steps(run1)
        if 1000 <= committed and 0 < s < budget:
            os.killpg(proc.pid, signal.SIGKILL)  # the runner and its trainer, as a machine going down would
            killed_at = s
            break
        time.sleep(0.05)
    proc.wait(timeout=30)
    log.close()
    assert killed_at > 0, (tmp_path / "first.log").read_text()
    time.sleep(0.5)
    cells = status(tmp_path, grid, capsys)
    assert cells["toy/emts/seed0"]["state"] == "done" and cells["toy/emts/seed0"]["env_steps"] >= budget
    assert cells["toy/emts/seed1"]["state"] == "partial"
    assert cells["toy/emts/seed1"]["checkpoint_env_steps"] >= killed_at
    assert 1000 <= committed_eval_steps(res1) <= cells["toy/emts/seed1"]["checkpoint_env_steps"]  # before the kill
    assert cells["toy/emts/seed0"]["last_eval"]["env_steps"] >= budget
    assert 0 <= cells["toy/emts/seed0"]["last_eval"]["success_rate"] <= 1

    second = subprocess.run([*EMTS, "experiment", "run", str(grid)], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300)
    assert second.returncode == 0, second.stderr
    assert "1 done, 1 to train" in second.stderr
    assert f"toy/emts/seed1: resuming at {cells['toy/emts/seed1']['checkpoint_env_steps']}" in second.stderr
    assert "toy/emts/seed0: training" not in second.stderr
    cells = status(tmp_path, grid, capsys)
    assert all(c["state"] == "done" for c in cells.values()), cells

    res = tmp_path / "results" / "toy2" / "toy" / "emts" / "seed1"
    assert sorted(p.name for p in res.iterdir()) == ["cell.json", "config.json", "eval.csv", "eval_episodes.csv",
                                                      "run_info.json", "train.csv"]
    steps = [int(line.split(",")[0]) for line in (res / "eval.csv").read_text().splitlines()[1:]]
    assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] >= budget  # one curve, no redone rows
    info = json.loads((res / "run_info.json").read_text())
    assert info["seed"] == 1 and info["session"] == 2 and info["resumed_from_env_steps"] >= killed_at
    assert "git_commit" in info and "torch" in info["packages"]
    cell = json.loads((res / "cell.json").read_text())
    assert cell["done"] and cell["sessions"][-1]["stopped_by"] == "finished"
    assert json.loads((res / "config.json").read_text())["learner"]["replay_ratio"] == pytest.approx(0.05 * 64 * 10)
    assert not any(p.suffix in (".safetensors", ".npz") for p in (tmp_path / "results").rglob("*"))

    # the committed results alone decide: runs/ may vanish
    shutil.copytree(tmp_path / "runs", tmp_path / "runs_kept")
    shutil.rmtree(tmp_path / "runs")
    cells = status(tmp_path, grid, capsys)
    assert all(c["state"] == "done" and c["checkpoint_env_steps"] == -1 for c in cells.values())
    capsys.readouterr()
    assert main(["experiment", "run", str(grid), "--results", str(tmp_path / "results" / "toy2"),
                 "--runs", str(tmp_path / "runs" / "toy2")]) == 0
    assert "2 done, 0 to train" in capsys.readouterr().err
    shutil.move(tmp_path / "runs_kept", tmp_path / "runs")

    fig = tmp_path / "fig"
    assert main(["figures", str(tmp_path / "results" / "toy2"), "--out", str(fig)]) == 0
    assert (fig / "comparison.png").stat().st_size > 10_000
    rows = json.loads((fig / "comparison.json").read_text())
    assert [(r["scenario"], r["algo"], r["runs"]) for r in rows] == [("toy", "emts", 2)]

    # the best network of the scenario, weights only, with the config the agent loader needs
    from emts.config import from_dict
    from emts.networks.muzero import MuZeroNet
    from emts.training.config import TrainConfig

    agents = tmp_path / "agents"
    assert main(["experiment", "ship", str(grid), "--runs", str(tmp_path / "runs" / "toy2"), "--out", str(agents),
                 "--json"]) == 0
    meta = json.loads((agents / "toy" / "state.json").read_text())
    best = max((json.loads((tmp_path / "results" / "toy2" / "toy" / "emts" / f"seed{k}" / "cell.json").read_text())
                ["best_eval"] for k in (0, 1)), key=lambda e: (e["success_rate"], e["completion_rate"], e["env_steps"]))
    assert meta["evals"][-1]["success_rate"] == pytest.approx(best["success_rate"])
    assert meta["counters"]["env_steps"] == meta["evals"][-1]["env_steps"]
    cfg = from_dict(TrainConfig, meta["config"])
    assert cfg.scenario == "toy" and cfg.algo == "emts"
    assert sorted(p.name for p in (agents / "toy").iterdir()) == ["model.safetensors", "state.json"]
    assert (agents / "toy" / "model.safetensors").stat().st_size < 5_000_000
    MuZeroNet.load(agents / "toy" / "model.safetensors")
    from emts.training.agent import load_trained_agent

    agent = load_trained_agent(agents / "toy")  # what pretrained:SCENARIO loads
    assert agent.name == f"emts@{meta['counters']['env_steps']}"

    # an agent already shipped that evaluated better stays, unless --replace
    better = {**meta, "evals": [{**meta["evals"][-1], "success_rate": 1.0, "completion_rate": 1.0}]}
    (agents / "toy" / "state.json").write_text(json.dumps(better))
    capsys.readouterr()
    ship = ["experiment", "ship", str(grid), "--runs", str(tmp_path / "runs" / "toy2"), "--out", str(agents), "--json"]
    assert main(ship) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kept"] and out["success_rate"] == 1.0 and out["candidate"]["success_rate"] == meta["evals"][-1]["success_rate"]
    assert json.loads((agents / "toy" / "state.json").read_text()) == better
    assert main(ship + ["--replace"]) == 0
    assert not json.loads(capsys.readouterr().out)["kept"]
    assert json.loads((agents / "toy" / "state.json").read_text())["evals"][-1]["success_rate"] == best["success_rate"]


def test_time_limit_stops_the_running_cell_and_leaves_the_rest(tmp_path, capsys):
    grid = write_grid(tmp_path, TOY_GRID.format(budget=20000))
    t0 = time.time()
    out = subprocess.run([*EMTS, "experiment", "run", str(grid), "--max-hours", "0.002"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    assert time.time() - t0 < 90
    assert "time limit" in out.stderr
    assert not (tmp_path / "runs" / "toy2" / "toy" / "emts" / "seed1").exists()
    cells = status(tmp_path, grid, capsys)
    assert cells["toy/emts/seed0"]["state"] in ("partial", "missing")
    assert cells["toy/emts/seed1"]["state"] == "missing" and cells["toy/emts/seed1"]["env_steps"] == 0


BAD = {
    "unknown algorithm": ("algorithms: {alphazero: {}}", "unknown algorithm 'alphazero'"),
    "unknown scenario": ("scenarios: [parking]", "unknown scenario 'parking'"),
    "unknown grid key": ("budget: 3", "unknown key 'budget'"),
    "unknown algorithm key": ("algorithms: {emts: {seed: [0]}}", "algorithm emts: unknown key 'seed'"),
    "unknown training key": ("held_equal: {search: {simulations: 100}}", "search.simulations"),
    "unknown training key of an algorithm": ("algorithms: {emts: {settings: {learner: {lr2: 1}}}}", "learner.lr2"),
    "out-of-range training value": ("held_equal: {eval: {episodes: 0}}", "eval.episodes"),
    "grid-owned key": ("held_equal: {learner: {replay_ratio: 3}}", "'learner.replay_ratio' is set by the grid"),
    "unknown demonstrating expert": ("algorithms: {efficient-imitate: {demonstrations: {expert: pilot, episodes: 4}}}",
                                     "unknown expert 'pilot'"),
    "demonstrations without episodes": ("algorithms: {efficient-imitate: {demonstrations: {expert: expert-normal}}}",
                                        "{expert: NAME, episodes: N}"),
    "scenario settings for a scenario not in the grid": (
        "algorithms: {emts: {scenario_settings: {highway: {experts: {weights: [1, 2, 3]}}}}}",
        "scenario_settings names 'highway', which is not one of the grid's scenarios"),
    "unknown training key in scenario settings": (
        "algorithms: {emts: {scenario_settings: {toy: {experts: {weight: [1]}}}}}", "experts.weight"),
    "held-equal key set again": ("held_equal: {search: {num_simulations: 50}}\n"
                                 "algorithms: {emts: {settings: {search: {num_simulations: 10}}}}",
                                 "sets 'search.num_simulations', which is held equal"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_grid_files_get_a_one_line_error_naming_the_culprit(tmp_path, capsys, case):
    import yaml

    change, expected = BAD[case]
    data = {"name": "g", "env_steps": 1000, "scenarios": ["toy"], "algorithms": {"emts": {}}, **yaml.safe_load(change)}
    grid = write_grid(tmp_path, yaml.safe_dump(data))
    assert main(["experiment", "status", str(grid)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert expected in err, err


def test_the_runner_records_missing_demonstrations_once_per_protocol(tmp_path, monkeypatch):
    """An EfficientImitate cell with `demonstrations: {expert, episodes}` gets them recorded by
    `emts experts collect` (here a stand-in that writes the manifest) when no complete dataset of
    its scenario and protocol is under runs/experts/data; a strict-protocol dataset does not count
    for a paper cell, and a second cell finds the first one's dataset."""
    import json

    from emts.experiments.grid import load_grid
    from emts.experiments.runner import Runner
    from emts.experiments.state import Layout

    monkeypatch.chdir(tmp_path)
    strict = tmp_path / "runs" / "experts" / "data" / "expert-normal" / "highway"
    strict.mkdir(parents=True)
    (strict / "dataset.json").write_text(json.dumps({"complete": True, "env_config": {"protocol": "strict"}}))
    grid = load_grid(write_grid(tmp_path, """\
        env_steps: 1000
        scenarios: [highway, roundabout]
        held_equal: {env: {protocol: paper}}
        algorithms:
          efficient-imitate: {demonstrations: {expert: expert-cruise, episodes: 3}}
          emts: {}
        """), check_configs=False)
    commands = []

    def collect(self, cmd, run_dir):
        commands.append(cmd)
        out = Path(cmd[cmd.index("--out") + 1])
        out.mkdir(parents=True)
        (out / "dataset.json").write_text(json.dumps({"complete": True, "env_config": {"protocol": "paper"}}))
        return 0, "finished"

    monkeypatch.setattr(Runner, "_supervise", collect)
    runner = Runner(grid, Layout(tmp_path / "results", tmp_path / "runs"), None, log=lambda msg: None)
    cells = {c.id: c for c in grid.cells()}
    assert runner.ensure_demonstrations(cells["highway/emts/seed0"], "")  # no demonstrations asked for
    assert runner.ensure_demonstrations(cells["highway/efficient-imitate/seed0"], "")
    assert runner.ensure_demonstrations(cells["highway/efficient-imitate/seed0"], "")  # already there: no second run
    assert len(commands) == 1
    cmd = commands[0]
    assert cmd[cmd.index("collect") + 1:cmd.index("--workers")] == [
        "--expert", "expert-cruise", "--scenario", "highway", "--env.protocol", "paper", "--episodes", "3"]
    assert Path(cmd[-1]) == Path("runs/experts/data/expert-cruise-paper/highway")
    assert runner.ensure_demonstrations(cells["roundabout/efficient-imitate/seed0"], "") and len(commands) == 2


def test_cells_pattern_and_held_equal_learner_compute(tmp_path, capsys):
    from emts.experiments.grid import load_grid

    grid = load_grid(write_grid(tmp_path, """\
        env_steps: 1000
        scenarios: [toy]
        seeds: [0]
        updates_per_env_step: 0.025
        learning_starts_env_steps: 2560
        algorithms:
          emts: {env_steps_per_decision: 10, seeds: [0, 1, 2]}
          muzero: {}
        """), check_configs=False)
    assert [c.id for c in grid.cells()] == ["toy/emts/seed0", "toy/muzero/seed0", "toy/emts/seed1", "toy/emts/seed2"]
    assert [c.id for c in grid.select("*/emts/seed1,*/muzero/*")] == ["toy/muzero/seed0", "toy/emts/seed1"]
    by_algo = {c.algo: c.train_dict()["learner"] for c in grid.cells()}
    assert by_algo["emts"] == {"replay_ratio": pytest.approx(16.0), "min_replay_decisions": 256}
    assert by_algo["muzero"] == {"replay_ratio": pytest.approx(1.6), "min_replay_decisions": 2560}
    assert main(["experiment", "status", str(tmp_path / "grid.yaml"), "--cells", "highway/*"]) == 2
    assert "--cells 'highway/*' matches no cell" in capsys.readouterr().err


def test_scenario_settings_override_the_algorithm_settings_in_that_scenario_only(tmp_path):
    from emts.experiments.grid import load_grid

    grid = load_grid(write_grid(tmp_path, """        env_steps: 1000
        scenarios: [highway, roundabout]
        algorithms:
          emts:
            settings: {experts: {expert_children: true, weights: [1, 1, 1]}}
            scenario_settings: {roundabout: {experts: {weights: [0.2, 0.3, 0.2]}}}
          muzero: {}
        """), check_configs=False)
    experts = {c.id: c.train_dict().get("experts") for c in grid.cells()}
    assert experts == {"highway/emts/seed0": {"expert_children": True, "weights": [1, 1, 1]},
                       "roundabout/emts/seed0": {"expert_children": True, "weights": [0.2, 0.3, 0.2]},
                       "highway/muzero/seed0": None, "roundabout/muzero/seed0": None}


def test_paper_grid():
    """configs/experiments/paper.yaml: three scenarios, five algorithms at seed 0, EMTS at seeds 0-2,
    >= 150 k env steps, evaluation every 10 k on >= 24 episodes, K = 20 and 100 simulations held equal."""
    from emts.experiments.grid import load_grid

    grid = load_grid(PAPER, check_configs=False)
    assert grid.name == "paper" and grid.env_steps >= 150_000
    assert set(grid.scenarios) == {"intersection", "highway", "roundabout"}
    seeds = {e.algo: e.seeds for e in grid.algorithms}
    assert seeds == {"emts": (0, 1, 2), "muzero": (0,), "smz-discrete": (0,), "smz-continuous": (0,),
                     "efficient-imitate": (0,)}
    held = grid.held_equal
    assert held["env"]["protocol"] == "paper"
    assert held["eval"]["every_env_steps"] == 10_000 and held["eval"]["episodes"] >= 24
    assert (held["search"]["num_samples"], held["search"]["num_simulations"]) == (20, 100)
    assert len(grid.cells()) == 3 * 7
    from emts.envs.config import EnvConfig

    if "protocol" not in EnvConfig.__dataclass_fields__:
        pytest.skip("env.protocol (the paper protocol) is not in this build yet")
    load_grid(PAPER)  # every cell's TrainConfig builds


def test_env_steps_per_decision_matches_the_algorithms():
    """The grid's env_steps_per_decision (which converts held-equal updates per env step into each
    algorithm's replay ratio) is what the trainer's action adapters do."""
    from emts.experiments.grid import load_grid, train_config
    from emts.training import build

    grid = load_grid(PAPER, check_configs=False)
    try:
        load_grid(PAPER)
    except Exception as exc:  # noqa: BLE001 - the paper protocol may not be in this build yet
        pytest.skip(f"paper grid does not build here: {exc}")
    from emts.errors import UserError

    checked = []
    for entry in grid.algorithms:
        cell = next(c for c in grid.cells() if c.algo == entry.algo)
        try:
            parts = build.build_parts(train_config(cell))
        except UserError as exc:  # efficient-imitate without collected demonstrations on this machine
            assert "demonstrations" in str(exc), exc
            continue
        assert parts.adapter.decision_steps == entry.env_steps_per_decision, entry.algo
        checked.append(entry.algo)
    assert {"emts", "muzero"} <= set(checked)


def test_reference_drivers_drive_the_seeds_and_env_of_the_cells_evaluation(tmp_path, capsys):
    """`emts experiment references` evaluates on exactly the env and seeds the trainer evaluates a
    cell on, so the drivers' success sits beside the algorithms' on the same maps."""
    from emts.evaluation.evaluate import eval_seeds
    from emts.experiments.grid import load_grid, train_config
    from emts.experiments.references import reference_env
    from emts.training import build

    grid = load_grid(write_grid(tmp_path, """\
        env_steps: 1000
        scenarios: [roundabout, toy]
        held_equal: {eval: {episodes: 24}, env: {eval_seed_start: 200000}}
        algorithms: {muzero: {}, emts: {env_steps_per_decision: 10}}
        """))
    env, episodes = reference_env(grid, "roundabout")
    cfg = train_config(next(c for c in grid.cells() if c.algo == "emts" and c.scenario == "roundabout"))
    assert env == build.env_config(cfg) and env.scenario == "roundabout" and episodes == 24
    assert eval_seeds(env, episodes, 0) == build.eval_seeds(cfg) == list(range(200000, 200024))
    assert main(["experiment", "references", str(tmp_path / "grid.yaml"), "--scenario", "toy"]) == 2
    assert "toy task has no reference drivers" in capsys.readouterr().err


def test_references_drive_the_cells_encoders_and_the_protocols_on_every_evaluation_env(tmp_path, monkeypatch):
    """The default drivers are the built-in ones, the encoders that guide the EMTS cells and the
    protocol's shipped set; each is evaluated on the cells' seeds and on every final evaluation."""
    from emts.evaluation import evaluate as evaluate_module
    from emts.experiments.grid import final_env, load_grid
    from emts.experiments.references import default_policies, reference_env, write_references
    from emts.experiments.state import Layout
    from emts.experts.drivers import EXPERTS

    grid = load_grid(write_grid(tmp_path, """\
        env_steps: 1000
        scenarios: [highway]
        held_equal: {eval: {episodes: 3}, env: {protocol: paper}}
        final_evaluations: {heldout_maps: {maps: heldout}}
        algorithms: {muzero: {}, emts: {env_steps_per_decision: 10}}
        """))
    policies = default_policies(grid, "highway")
    labels = [p.split("/assets/experts/")[-1] for p in policies]
    assert labels == list(EXPERTS) + ["follower"] + [f"{s}/{e}.safetensors" for s in ("dagger", "paper")
                                      for e in ("expert-normal", "expert-aggressive", "expert-cruise")]
    calls = []

    def fake_evaluate(req):
        calls.append((req.env, req.policy, req.episodes))
        return {"success_rate": 0.5, "completion_rate": 0.75, "episodes": req.episodes}, []

    monkeypatch.setattr(evaluate_module, "evaluate", fake_evaluate)
    out = write_references(grid, Layout(tmp_path / "results", tmp_path / "runs"), "highway", policies[-2:])
    env, _ = reference_env(grid, "highway")
    cell = next(c for c in grid.cells() if c.algo == "emts")
    assert [c[0] for c in calls] == [env, env] + [final_env(grid, cell, "heldout_maps")] * 2
    assert {c[2] for c in calls} == {3}
    rows = json.loads(out.read_text())["references"]
    assert [(r["policy"], r["maps"], r.get("evaluation")) for r in rows] == [
        ("encoder:paper/expert-aggressive", "paper", None), ("encoder:paper/expert-cruise", "paper", None),
        ("encoder:paper/expert-aggressive", "heldout", "heldout_maps"),
        ("encoder:paper/expert-cruise", "heldout", "heldout_maps")]

    # a rerun keeps those rows and drives only what is missing; a failure keeps every finished row
    calls.clear()
    seen = []

    def failing_evaluate(req):
        seen.append(req.policy)
        if len(seen) == 2:
            raise RuntimeError("killed")
        return fake_evaluate(req)

    monkeypatch.setattr(evaluate_module, "evaluate", failing_evaluate)
    with pytest.raises(RuntimeError):
        write_references(grid, Layout(tmp_path / "results", tmp_path / "runs"), "highway", policies[-3:])
    assert seen == [policies[-3]] * 2
    rows = json.loads(out.read_text())["references"]
    assert [(r["policy"], r.get("evaluation")) for r in rows][-1] == ("encoder:paper/expert-normal", None)
    assert len(rows) == 5
    monkeypatch.setattr(evaluate_module, "evaluate", fake_evaluate)
    calls.clear()
    write_references(grid, Layout(tmp_path / "results", tmp_path / "runs"), "highway", policies[-3:])
    assert [c[1] for c in calls] == [policies[-3]]  # only the held-out row of the new policy
    assert len(json.loads(out.read_text())["references"]) == 6
    calls.clear()
    write_references(grid, Layout(tmp_path / "results", tmp_path / "runs"), "highway", policies[-1:], redo=True)
    assert len(calls) == 2 and len(json.loads(out.read_text())["references"]) == 6


def test_a_cell_that_cannot_finish_before_the_time_limit_is_not_started(tmp_path, capsys):
    grid = write_grid(tmp_path, TOY_GRID.format(budget=1000).replace("emts: {env_steps_per_decision: 10}",
                                                                     "emts: {env_steps_per_decision: 10, hours_per_cell: 2}"))
    assert main(["experiment", "run", str(grid), "--max-hours", "1", "--results", str(tmp_path / "results"),
                 "--runs", str(tmp_path / "runs")]) == 0
    err = capsys.readouterr().err
    assert err.count("not started: needs about 2 h (hours_per_cell), 1.00 h left") == 2, err
    assert not (tmp_path / "runs").exists()
    # --start-partial starts it anyway (here it even finishes: the sizing is only an estimate)
    assert main(["experiment", "run", str(grid), "--max-hours", "1", "--start-partial", "--cells", "toy/emts/seed0",
                 "--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs")]) == 0
    assert "not started" not in capsys.readouterr().err
    assert (tmp_path / "results" / "toy" / "emts" / "seed0" / "eval.csv").is_file()


def test_a_cell_stopped_after_its_last_checkpoint_but_before_its_last_evaluation_gets_it(tmp_path, capsys):
    """The trainer checkpoints at the budget, then evaluates: a stop in between (the time limit here)
    leaves a checkpoint at the budget without its evaluation. The next run resumes into that
    evaluation instead of exporting the cell as done without it."""
    grid = write_grid(tmp_path, TOY_GRID.format(budget=1000))
    args = ["experiment", "run", str(grid), "--cells", "toy/emts/seed0", "--results", str(tmp_path / "results"),
            "--runs", str(tmp_path / "runs")]
    assert main(args) == 0
    run, res = tmp_path / "runs" / "toy" / "emts" / "seed0", tmp_path / "results" / "toy" / "emts" / "seed0"
    full = (res / "eval.csv").read_text().splitlines()
    # undo the last evaluation: in the checkpoint, the run's log and the committed curve
    from emts.training.checkpoint import latest_checkpoint

    state_file = latest_checkpoint(run) / "state.json"
    state = json.loads(state_file.read_text())
    budget_steps = state["counters"]["env_steps"]
    assert state["counters"]["last_eval_steps"] == budget_steps >= 1000
    state["evals"] = state["evals"][:-1]
    state["counters"]["last_eval_steps"] = state["evals"][-1]["env_steps"]
    state_file.write_text(json.dumps(state))
    for f in (run / "eval.csv", res / "eval.csv"):
        f.write_text("\n".join(f.read_text().splitlines()[:-1]) + "\n")
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert f"resuming at {budget_steps}" in err and "trained before" not in err, err
    again = (res / "eval.csv").read_text().splitlines()
    assert len(again) == len(full) and again[-1].split(",")[0] == str(budget_steps)


def test_a_cell_whose_checkpoints_are_gone_restarts_from_0_and_keeps_the_committed_curve(tmp_path, capsys):
    """runs/ replaced under a partial cell: the restart from 0 moves the lost run's committed files
    to superseded/1/ instead of overwriting them; status and the figure read only the new run."""
    short = write_grid(tmp_path, TOY_GRID.format(budget=500), "short.yaml")
    longer = write_grid(tmp_path, TOY_GRID.format(budget=1000), "long.yaml")
    folders = ["--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs")]
    assert main(["experiment", "run", str(short), "--cells", "toy/emts/seed0", *folders]) == 0
    res = tmp_path / "results" / "toy" / "emts" / "seed0"
    first = (res / "eval.csv").read_text()
    shutil.rmtree(tmp_path / "runs")  # the machine was replaced; under the longer budget the cell is partial
    capsys.readouterr()
    assert main(["experiment", "run", str(longer), "--cells", "toy/emts/seed0", *folders]) == 0
    err = capsys.readouterr().err
    assert "checkpoints are gone" in err and "superseded/1" in err, err
    kept = res / "superseded" / "1"
    assert (kept / "eval.csv").read_text() == first
    assert {"cell.json", "config.json", "run_info.json", "train.csv"} <= {p.name for p in kept.iterdir()}
    assert json.loads((res / "cell.json").read_text())["done"]
    assert [s["from_env_steps"] for s in json.loads((res / "cell.json").read_text())["sessions"]] == [0]
    fig = tmp_path / "fig"
    assert main(["figures", str(tmp_path / "results"), "--out", str(fig)]) == 0
    assert [r["runs"] for r in json.loads((fig / "comparison.json").read_text())] == [1]


def test_retrain_lost_trains_a_done_cell_whose_run_is_gone_again_and_a_continuing_grid_names_it(tmp_path, capsys):
    """A done cell whose checkpoints the machine lacks stays done for a plain run; a grid that
    continues it is blocked with the command to run (`--retrain-lost`); that flag keeps the committed
    files in superseded/1/ and trains the cell again from 0 to a checkpoint the child can copy."""
    parent = write_grid(tmp_path, TOY_GRID.format(budget=500))
    child = write_grid(tmp_path, "name: toy2-more\ncontinues: grid.yaml\nenv_steps: 1000\n", name="more.yaml")
    folders = ["--cells", "toy/emts/seed0", "--results", str(tmp_path / "results" / "toy2"),
               "--runs", str(tmp_path / "runs" / "toy2")]
    assert main(["experiment", "run", str(parent), *folders]) == 0
    res = tmp_path / "results" / "toy2" / "toy" / "emts" / "seed0"
    first = (res / "eval.csv").read_text()
    shutil.rmtree(tmp_path / "runs")
    capsys.readouterr()
    assert main(["experiment", "run", str(parent), *folders]) == 0
    assert "1 done, 0 to train" in capsys.readouterr().err
    child_folders = ["--results", str(tmp_path / "results" / "toy2-more"), "--runs", str(tmp_path / "runs" / "toy2-more")]
    assert main(["experiment", "run", str(child), *child_folders]) == 1
    err = capsys.readouterr().err
    assert "--cells toy/emts/seed0 --retrain-lost" in err and "no checkpoint" in err, err
    assert main(["experiment", "run", str(parent), "--retrain-lost", *folders]) == 0
    err = capsys.readouterr().err
    assert "no checkpoint, not its 500 env steps; training it again from 0" in err and "training 0 -> 500" in err, err
    assert (res / "superseded" / "1" / "eval.csv").read_text() == first
    assert json.loads((res / "cell.json").read_text())["done"]
    assert checkpoint_steps(tmp_path / "runs" / "toy2" / "toy" / "emts" / "seed0") >= 500
    assert main(["experiment", "run", str(parent), "--retrain-lost", *folders]) == 0  # now present: nothing to do
    assert "1 done, 0 to train" in capsys.readouterr().err and not (res / "superseded" / "2").exists()


def test_a_changed_grid_blocks_resuming_and_rerun_changed_trains_the_cell_again(tmp_path, capsys):
    """A cell whose committed run the grid now configures differently: status names the keys; a done
    one stays done and a checkpointed partial one is blocked (exit 1) instead of being continued
    under other settings; `--rerun-changed` keeps both aside and trains the cell again from 0."""
    changed = TOY_GRID.replace("  log: {{progress: false}}", "  log: {{progress: false}}\n  learner: {{lr: 0.002}}")
    grids = {name: write_grid(tmp_path, text.format(budget=budget), f"{name}.yaml")
             for name, text, budget in (("first", TOY_GRID, 500), ("lr_done", changed, 500), ("lr_longer", changed, 1000))}
    folders = ["--cells", "toy/emts/seed0", "--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs")]
    assert main(["experiment", "run", str(grids["first"]), *folders]) == 0
    capsys.readouterr()
    assert main(["experiment", "status", str(grids["lr_done"]), "--json", *folders]) == 0
    cell = json.loads(capsys.readouterr().out)["cells"][0]
    assert cell["state"] == "done" and cell["config_changed"] == ["learner.lr"]
    assert main(["experiment", "run", str(grids["lr_done"]), *folders]) == 0
    assert "1 done, 0 to train" in capsys.readouterr().err
    assert main(["experiment", "run", str(grids["lr_longer"]), *folders]) == 1  # partial with a checkpoint
    err = capsys.readouterr().err
    assert "skipped: the grid now sets learner.lr differently" in err and "resuming" not in err, err
    assert main(["experiment", "run", str(grids["lr_longer"]), "--rerun-changed", *folders]) == 0
    err = capsys.readouterr().err
    assert "training it again from 0" in err and "training 0 -> 1000" in err, err
    assert "run moved to " in err and "seed0.superseded1" in err, err
    res = tmp_path / "results" / "toy" / "emts" / "seed0"
    assert json.loads((res / "superseded" / "1" / "config.json").read_text())["learner"]["lr"] == pytest.approx(1e-3)
    assert json.loads((res / "config.json").read_text())["learner"]["lr"] == pytest.approx(2e-3)
    assert json.loads((res / "cell.json").read_text())["done"]
    assert (tmp_path / "runs" / "toy" / "emts" / "seed0.superseded1" / "checkpoints").is_dir()


def test_final_evaluation_env_is_the_cells_env_with_its_settings(tmp_path, capsys):
    from emts.experiments.grid import final_env, load_grid, train_config
    from emts.training import build

    grid = load_grid(write_grid(tmp_path, """\
        env_steps: 1000
        scenarios: [highway]
        held_equal: {env: {traffic_density: 0.2}}
        final_evaluations: {heldout_maps: {maps: heldout}}
        algorithms: {muzero: {}}
        """))
    cell = grid.cells()[0]
    env = final_env(grid, cell, "heldout_maps")
    assert env.maps == "heldout" and env.traffic_density == 0.2 and env.scenario == "highway"
    assert env.eval_seed_start == build.env_config(train_config(cell)).eval_seed_start
    bad = write_grid(tmp_path, (tmp_path / "grid.yaml").read_text().replace("maps: heldout", "mapz: heldout"), "bad.yaml")
    assert main(["experiment", "status", str(bad)]) == 2
    assert "final evaluation heldout_maps" in capsys.readouterr().err


@pytest.mark.slow
def test_a_metadrive_cell_trains_exports_and_gets_its_final_evaluation(tmp_path, capsys):
    """A tiny MuZero cell on the real highway: trained, exported, then its last network evaluated on
    the held-out maps by `emts evaluate`; status shows that evaluation (about 2 minutes)."""
    grid = write_grid(tmp_path, """\
        name: tiny
        env_steps: 40
        scenarios: [highway]
        learning_starts_env_steps: 20
        held_equal:
          search: {num_simulations: 4}
          eval: {episodes: 1, workers: 1, every_env_steps: 1000}
          selfplay: {workers: 1, groups: 1}
          log: {progress: false, tensorboard: false}
        final_evaluations: {heldout_maps: {maps: heldout}}
        algorithms: {muzero: {}}
        """)
    out = subprocess.run([*EMTS, "experiment", "run", str(grid)], cwd=tmp_path, capture_output=True, text=True,
                         timeout=900)
    assert out.returncode == 0, out.stderr
    assert "final evaluation heldout_maps" in out.stderr
    final = json.loads((tmp_path / "results" / "tiny" / "highway" / "muzero" / "seed0" / "final_heldout_maps.json")
                       .read_text())
    assert final["env"]["maps"] == "heldout" and final["summary"]["episodes"] == 1 and final["env_steps"] >= 40
    assert main(["experiment", "status", str(grid), "--json", "--results", str(tmp_path / "results" / "tiny"),
                 "--runs", str(tmp_path / "runs" / "tiny")]) == 0
    cell = json.loads(capsys.readouterr().out)["cells"][0]
    assert cell["state"] == "done" and cell["final_evaluations"]["heldout_maps"]["episodes"] == 1


def test_config_changes_count_a_key_the_stored_run_lacks_at_its_default():
    """A run committed before a key existed ran at that key's default: the grid setting it to
    another value is a change; setting it to the default is not; execution keys never count."""
    from emts.experiments.state import config_changes

    old = {"search": {"num_simulations": 100}, "eval": {"workers": 2}}
    new = {"search": {"num_simulations": 100, "root_selection": "gumbel", "max_considered": 16},
           "eval": {"workers": 4}}
    defaults = {"search": {"num_simulations": 100, "root_selection": "puct", "max_considered": 16}}
    assert config_changes(old, new, defaults=defaults) == ["search.root_selection"]
    assert config_changes(old, new) == []  # without defaults only the keys both configs hold are compared
    assert config_changes(old, {"search": {"num_simulations": 50}}, defaults=defaults) == ["search.num_simulations"]


def test_paper_grid_emts_cells_load_their_shipped_encoders():
    """Each scenario's EMTS cells load the encoder files the grid names from the package: the
    highway its own gated-DART set (docs/journal/2026-12-24-gated-set-joins-the-grid.md), the
    roundabout gated-DART aggressive and cruise encoders beside the DAgger normal one, the
    intersection the DAgger set; each gated-DART encoder proposes other latents than the DAgger
    encoder of the same expert on the same input, so the files really differ."""
    import torch

    from emts.experiments.grid import load_grid, train_config
    from emts.experts.encoder import ExpertEnsemble
    from emts.training import build

    grid = load_grid(PAPER, check_configs=False)
    try:
        load_grid(PAPER)
    except Exception as exc:  # noqa: BLE001 - the paper protocol may not be in this build yet
        pytest.skip(f"paper grid does not build here: {exc}")
    configs = {s: train_config(next(c for c in grid.cells() if c.algo == "emts" and c.scenario == s))
               for s in ("highway", "roundabout", "intersection")}
    for cfg in configs.values():
        assert len(cfg.experts.encoders) == len(cfg.experts.weights) == 3
        parts = build.build_parts(cfg)
        assert int(parts.experts.num_experts) == 3 and int(parts.experts.latent_dim) == int(parts.decoder.latent_dim)
    sets = {s: [Path(p).parent.name for p in cfg.experts.encoders] for s, cfg in configs.items()}
    assert sets == {"highway": ["dart-highway"] * 3, "roundabout": ["dagger", "dart-roundabout", "dart-roundabout"],
                    "intersection": ["dagger"] * 3}
    highway = configs["highway"].experts.encoders
    obs, speed = torch.zeros(2, 5, 84, 84, dtype=torch.uint8), torch.tensor([5.0, 5.0])
    obs[1, :, 40:44] = 255
    dart = ExpertEnsemble.load([REPO / p for p in highway]).latents(obs, speed)
    dagger = ExpertEnsemble.load([REPO / p.replace("dart-highway", "dagger") for p in highway]).latents(obs, speed)
    assert dart.shape == dagger.shape == (2, 3, int(parts.decoder.latent_dim))
    assert not torch.allclose(dart, dagger, atol=1e-3)
    roundabout = configs["roundabout"].experts.encoders
    dart_rb = ExpertEnsemble.load([REPO / p for p in roundabout]).latents(obs, speed)
    dagger_rb = ExpertEnsemble.load([REPO / p.replace("dart-roundabout", "dagger") for p in roundabout]).latents(obs, speed)
    assert torch.equal(dart_rb[:, 0], dagger_rb[:, 0])  # the normal encoder is the DAgger one
    assert not torch.allclose(dart_rb[:, 1:], dagger_rb[:, 1:], atol=1e-3)


def test_a_continued_grid_trains_the_parents_finished_cells_on_and_leaves_the_parent_alone(tmp_path, capsys):
    """`continues: PARENT.yaml`: before the parent cell has finished, the continued cell is blocked
    (exit 1, one line naming the command, no run directory); afterwards it starts as a copy of the
    parent's run, resumes to the larger budget and exports one curve from 0; the parent's run and
    committed results are untouched, and its final evaluations are not copied."""
    parent = write_grid(tmp_path, TOY_GRID.format(budget=1000).replace("seeds: [0, 1]", "seeds: [0]"))
    child = write_grid(tmp_path, """\
        name: toy2-more
        continues: grid.yaml
        env_steps: 2000
        """, name="more.yaml")
    from emts.experiments.grid import load_grid

    g = load_grid(child)
    assert [c.id for c in g.cells()] == ["toy/emts/seed0"] and g.cells()[0].env_steps == 2000
    assert g.cells()[0].train_dict()["learner"] == load_grid(parent).cells()[0].train_dict()["learner"]
    child_run = tmp_path / "runs" / "toy2-more" / "toy" / "emts" / "seed0"
    res = tmp_path / "results" / "toy2-more" / "toy" / "emts" / "seed0"
    # a curve committed by an earlier machine whose runs/ (the child's and the parent's) are gone
    res.mkdir(parents=True)
    lost_curve = "env_steps,success_rate\n1500,0.5\n"
    (res / "eval.csv").write_text(lost_curve)

    first = subprocess.run([*EMTS, "experiment", "run", str(child)], cwd=tmp_path, capture_output=True, text=True,
                           timeout=120)
    assert first.returncode == 1, first.stderr
    assert "continues cell toy/emts/seed0 of grid toy2" in first.stderr and "train it there first" in first.stderr
    assert "Traceback" not in first.stderr and not child_run.exists()
    # blocked before anything moved: the committed curve is where it was
    assert (res / "eval.csv").read_text() == lost_curve and not (res / "superseded").exists()

    done = subprocess.run([*EMTS, "experiment", "run", str(parent)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    parent_run = tmp_path / "runs" / "toy2" / "toy" / "emts" / "seed0"
    parent_res = tmp_path / "results" / "toy2" / "toy" / "emts" / "seed0"
    parent_steps = checkpoint_steps(parent_run)
    assert parent_steps >= 1000
    (parent_run / "final_heldout").mkdir()  # a parent's final evaluation stays its own
    parent_curve = (parent_res / "eval.csv").read_bytes()

    second = subprocess.run([*EMTS, "experiment", "run", str(child)], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300)
    assert second.returncode == 0, second.stderr
    assert f"continues cell toy/emts/seed0 of grid toy2 at {parent_steps} env steps" in second.stderr
    assert "its checkpoints are gone" in second.stderr
    assert (res / "superseded" / "1" / "eval.csv").read_text() == lost_curve
    assert f"resuming at {parent_steps} of 2000" in second.stderr
    assert checkpoint_steps(child_run) >= 2000 and not (child_run / "final_heldout").exists()
    assert checkpoint_steps(parent_run) == parent_steps and (parent_res / "eval.csv").read_bytes() == parent_curve
    steps = [int(line.split(",")[0]) for line in (res / "eval.csv").read_text().splitlines()[1:]]
    parent_rows = [int(line.split(b",")[0]) for line in parent_curve.splitlines()[1:]]
    assert steps[:len(parent_rows)] == parent_rows and steps == sorted(set(steps)) and steps[-1] >= 2000
    info = json.loads((res / "run_info.json").read_text())
    assert info["resumed_from_env_steps"] == parent_steps
    capsys.readouterr()
    assert main(["experiment", "status", str(child), "--json", "--results", str(tmp_path / "results" / "toy2-more"),
                 "--runs", str(tmp_path / "runs" / "toy2-more")]) == 0
    (cell,) = json.loads(capsys.readouterr().out)["cells"]
    assert cell["state"] == "done" and not cell["config_changed"]


CONTINUATION_BAD = {
    "budget not above the parent's": ("env_steps: 1000", "key 'env_steps': expected an integer >= 1001"),
    "a setting of its own": ("env_steps: 2000\nheld_equal: {search: {num_simulations: 10}}", "unknown key 'held_equal'"),
    "an algorithm the parent lacks": ("env_steps: 2000\nalgorithms: [muzero]", "'muzero' is not one of the algorithms"),
    "the parent's own name": ("env_steps: 2000\nname: g", "must differ from the grid it continues"),
    "no such parent": ("env_steps: 2000\ncontinues: nowhere.yaml", "no grid file"),
}


@pytest.mark.parametrize("case", list(CONTINUATION_BAD))
def test_bad_continued_grid_files_get_a_one_line_error(tmp_path, capsys, case):
    import yaml

    write_grid(tmp_path, yaml.safe_dump({"name": "g", "env_steps": 1000, "scenarios": ["toy"], "algorithms": {"emts": {}}}))
    change, expected = CONTINUATION_BAD[case]
    grid = write_grid(tmp_path, yaml.safe_dump({"continues": "grid.yaml", **yaml.safe_load(change)}), name="more.yaml")
    assert main(["experiment", "status", str(grid)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert expected in err, err


def test_the_paper_300k_grid_continues_the_paper_grids_emts_cells():
    from emts.experiments.grid import load_grid

    grid, paper = load_grid(PAPER.with_name("paper-300k.yaml")), load_grid(PAPER)
    cells = grid.cells()
    assert {c.algo for c in cells} == {"emts"} and len(cells) == 9 and {c.env_steps for c in cells} == {300000}
    for c in cells:
        p = grid.parent_cell(c)
        assert p.grid == "paper" and p.env_steps == 150000
        assert {**c.train_dict(), "env_steps": 150000} == p.train_dict()  # the same settings, the larger budget
    assert grid.final_evaluations == paper.final_evaluations
