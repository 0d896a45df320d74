import csv
import json

import pytest

from emts.cli import main


def _fake_run(root, name, algo, scenario, rows):
    d = root / name
    d.mkdir(parents=True)
    (d / "run_info.json").write_text(json.dumps({"config": {"algo": algo, "env": {"scenario": scenario}}}))
    with open(d / "eval.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["env_steps", "success_rate", "completion_rate"])
        w.writeheader()
        for s, a, b in rows:
            w.writerow({"env_steps": s, "success_rate": a, "completion_rate": b})
    return d


def test_figures_from_logged_runs(tmp_path, capsys):
    _fake_run(tmp_path / "runs", "emts_hw_0", "emts", "highway", [(0, 0.0, 0.2), (1000, 0.5, 0.8), (2000, 0.4, 0.9)])
    _fake_run(tmp_path / "runs", "emts_hw_1", "emts", "highway", [(0, 0.0, 0.1), (1000, 0.7, 0.9)])
    _fake_run(tmp_path / "runs", "mz_hw_0", "muzero", "highway", [(0, 0.0, 0.1), (2000, 0.1, 0.3)])
    out = tmp_path / "fig"
    assert main(["figures", str(tmp_path / "runs"), "--out", str(out)]) == 0
    assert (out / "comparison.png").stat().st_size > 10_000
    rows = {(r["algo"], r["scenario"]): r for r in json.loads((out / "comparison.json").read_text())}
    emts = rows[("emts", "highway")]
    assert emts["runs"] == 2
    assert emts["peak_success_rate"] == pytest.approx((0.5 + 0.7) / 2)
    assert emts["final_success_rate"] == pytest.approx((0.4 + 0.7) / 2)
    assert rows[("muzero", "highway")]["peak_completion_rate"] == pytest.approx(0.3)


def test_figures_bad_input(tmp_path, capsys):
    assert main(["figures", str(tmp_path / "missing")]) != 0
    assert "not found" in capsys.readouterr().err
    d = _fake_run(tmp_path, "r", "emts", "highway", [(0, 0.0, 0.0)])
    (d / "eval.csv").write_text("env_steps,success_rate,completion_rate\n10,abc,0.1\n")
    assert main(["figures", str(d), "--out", str(tmp_path / "o")]) != 0
    assert "non-numeric" in capsys.readouterr().err
