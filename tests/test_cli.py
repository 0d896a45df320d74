import json

import pytest

from cli_helpers import run_cli


@pytest.mark.parametrize("args, needle", [
    (["evaluate", "--scenario", "mountain", "--policy", "idm"], "unknown scenario"),
    (["evaluate", "--scenario", "highway", "--policy", "teleport"], "unknown policy"),
    (["evaluate", "--scenario", "highway", "--policy", "idm", "--env.traffic_density", "3"], "env.traffic_density"),
    (["evaluate", "--scenario", "highway", "--policy", "idm", "--env.lanes", "many"], "env.lanes"),
    (["evaluate", "--scenario", "highway", "--policy", "idm", "--config", "/no/such.yaml"], "not found"),
    (["evaluate", "--scenario", "highway", "--policy", "/no/such/run"], "unknown policy"),
])
def test_bad_input_is_one_line_without_traceback(args, needle):
    r = run_cli(*args)
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "ALSA" not in ln]
    assert len(lines) == 1, r.stderr
    assert needle in lines[0] and lines[0].startswith("emts: error:")
    assert "Traceback" not in r.stderr


def test_evaluate_json_real_episode(tmp_path):
    r = run_cli("evaluate", "--scenario", "highway", "--policy", "constant", "--episodes", "1",
                "--env.time_limit", "20", "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("success_rate", "completion_rate", "crash_rate", "out_of_road_rate", "timeout_rate",
                "mean_return", "episodes", "env_steps", "steps_per_second"):
        assert key in out
    assert out["episodes"] == 1 and out["env_steps"] == 20 and out["timeout_rate"] == 1.0
    saved = json.loads((tmp_path / "evaluation.json").read_text())
    assert saved["summary"]["env_steps"] == 20
    info = json.loads((tmp_path / "run_info.json").read_text())
    assert info["packages"]["metadrive-simulator"] == "0.4.3" and info["config"]["time_limit"] == 20


def _subcommands():
    """Every leaf command of the CLI, as argument lists (e.g. ["experts", "train"])."""
    import argparse

    from emts.cli import build_parser

    def walk(parser, prefix):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield prefix
            return
        for name, sub in subs[0].choices.items():
            yield from walk(sub, [*prefix, name])

    return list(walk(build_parser(), []))


def test_every_command_has_working_help(capsys):
    """--help renders for every command (argparse formats help strings: a bare '%' breaks it)."""
    from emts.cli import build_parser

    commands = _subcommands()
    assert len(commands) >= 10
    for cmd in commands:
        with pytest.raises(SystemExit) as exit_info:
            build_parser().parse_args([*cmd, "--help"])
        assert exit_info.value.code == 0, cmd
        assert "usage:" in capsys.readouterr().out, cmd


def test_report_resumes_and_adds_rows(tmp_path):
    """`emts report` writes its table after every row; a rerun drives only the missing rows, and
    one with other env settings drives that scenario again."""
    common = ("report", "--scenarios", "highway", "--episodes", "1", "--workers", "1", "--env.time_limit", "20",
              "--out", str(tmp_path))
    r = run_cli(*common, "--policies", "constant")
    assert r.returncode == 0, r.stderr
    first = json.loads((tmp_path / "report.json").read_text())
    assert [(row["scenario"], row["policy"], row["env_steps"]) for row in first["rows"]] == [("highway", "constant", 20)]
    assert first["rows"][0]["protocol"] == "strict" and first["rows"][0]["maps"] == "heldout"
    r = run_cli(*common, "--policies", "constant", "follower")
    assert r.returncode == 0, r.stderr
    second = json.loads((tmp_path / "report.json").read_text())
    assert [row["policy"] for row in second["rows"]] == ["constant", "follower"]
    assert second["rows"][0] == first["rows"][0]  # kept, not driven again (steps_per_second would differ)
    md = (tmp_path / "report.md").read_text()
    assert "| highway | strict | heldout | follower |" in md and "out of road" in md
    matrix = (tmp_path / "drivers.md").read_text().splitlines()
    assert matrix[0] == "| driver | highway: held-out maps |" and matrix[3].startswith("| constant | **0.00** / ")
    r = run_cli(*common[:-4], "--env.time_limit", "15", "--out", str(tmp_path), "--policies", "constant")
    assert r.returncode == 0, r.stderr
    third = json.loads((tmp_path / "report.json").read_text())
    assert [(row["policy"], row["env_steps"]) for row in third["rows"]] == [("constant", 15)]
    (tmp_path / "report.json").write_text("{not json")
    r = run_cli(*common, "--policies", "constant")
    assert r.returncode != 0 and "not a report" in r.stderr and "Traceback" not in r.stderr


def test_demo_drivers_drives_every_scenario(tmp_path, monkeypatch):
    """`emts demo --drivers` goes through `emts report` (every scenario, its four drivers); the
    driving itself is stubbed here, `test_report_resumes_and_adds_rows` drives for real."""
    from emts.cli import main
    import emts.evaluation.evaluate as ev

    driven = []

    def fake_evaluate(req):
        driven.append((req.env.scenario, req.policy, req.episodes))
        return {"scenario": req.env.scenario, "policy": req.policy, "episodes": req.episodes, "success_rate": 0.5,
                "completion_rate": 0.75, "crash_rate": 0.25, "out_of_road_rate": 0.0, "timeout_rate": 0.25,
                "mean_return": 1.0, "mean_speed_kmh": 20.0}, []

    monkeypatch.setattr(ev, "evaluate", fake_evaluate)
    assert main(["demo", "--drivers", "--episodes", "2", "--out", str(tmp_path)]) == 0
    assert [s for s, _, _ in driven] == ["highway"] * 4 + ["roundabout"] * 4 + ["intersection"] * 4
    assert {p for _, p, _ in driven} == {"idm", "ppo-expert", "expert-aggressive", "constant"}
    assert "| intersection | strict | heldout | constant | 0.50 | 0.75 |" in (tmp_path / "report.md").read_text()
