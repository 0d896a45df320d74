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


def test_figures_align_seeds_by_evaluation_name_training_scenarios_and_list_reference_drivers(tmp_path, capsys):
    """Seeds on one evaluation schedule are averaged evaluation by evaluation (a seed that stops a few
    steps later does not become the curve's last point alone); a training run's scenario is its
    config's ``scenario`` (its env.scenario keeps the default); reference drivers join the table."""
    from emts.evaluation.figures import load_curve, series

    for k, rows in enumerate([[(0, 0.0, 0.2), (1003, 0.5, 0.6), (2004, 0.5, 0.7)],
                              [(0, 0.25, 0.4), (1010, 0.25, 0.5), (2012, 1.0, 0.9)]]):
        d = _fake_run(tmp_path / "res", f"s{k}", "emts", "highway", rows)
        (d / "run_info.json").write_text(json.dumps({"config": {"algo": "emts", "scenario": "roundabout",
                                                                "env": {"scenario": "highway"}}}))
        (d / "final_heldout_maps.json").write_text(json.dumps({"name": "heldout_maps", "summary": {
            "episodes": 24, "success_rate": 0.25 * k, "completion_rate": 0.5}}))
    curves = [load_curve(tmp_path / "res" / f"s{k}") for k in (0, 1)]
    assert {c.scenario for c in curves} == {"roundabout"}
    x, mean, lo, hi = series(curves, "success_rate")
    assert x.tolist() == pytest.approx([0, 1006.5, 2008]) and mean.tolist() == pytest.approx([0.125, 0.375, 0.75])
    assert lo.tolist() == pytest.approx([0.0, 0.25, 0.5]) and hi.tolist() == pytest.approx([0.25, 0.5, 1.0])
    ref = tmp_path / "expert" / "evaluation.json"
    ref.parent.mkdir()
    ref.write_text(json.dumps({"summary": {"scenario": "roundabout", "policy": "expert-aggressive", "episodes": 24,
                                           "success_rate": 0.5, "completion_rate": 0.8}, "episodes": []}))
    (tmp_path / "other.json").write_text(json.dumps([{"scenario": "intersection", "policy": "idm", "episodes": 4,
                                                       "success_rate": 0.25, "completion_rate": 0.5}]))
    # `emts experiment references` output inside the results: a row per map set
    (tmp_path / "res" / "roundabout").mkdir()
    (tmp_path / "res" / "roundabout" / "references.json").write_text(json.dumps({"references": [
        {"scenario": "roundabout", "policy": "follower", "episodes": 24, "success_rate": 0.75,
         "completion_rate": 0.9, "maps": "paper", "crash_rate": 0.125, "out_of_road_rate": 0.0, "timeout_rate": 0.125},
        {"scenario": "roundabout", "policy": "follower", "episodes": 24, "success_rate": 0.25,
         "completion_rate": 0.6, "maps": "heldout", "evaluation": "heldout_maps"}]}))
    out = tmp_path / "fig"
    assert main(["figures", str(tmp_path / "res"), "--out", str(out), "--reference", str(ref.parent),
                 "--reference", str(tmp_path / "other.json")]) == 0
    rows = json.loads((out / "comparison.json").read_text())
    assert [(r["kind"], r["algo"], r.get("evaluation")) for r in rows] == [
        ("algorithm", "emts", None), ("final_evaluation", "emts", "heldout_maps"),
        ("reference", "expert-aggressive", ""), ("reference", "follower", ""),
        ("reference", "follower", "heldout_maps")]
    assert rows[1]["success_rate"] == pytest.approx(0.125) and rows[1]["episodes"] == 48
    assert rows[0]["peak_success_rate"] == pytest.approx(0.75) and rows[0]["final_success_rate_range"] == [0.5, 1.0]
    md = (out / "comparison.md").read_text()
    assert "| roundabout | expert-aggressive | curves | - | 24 | 0.50 | 0.80 | - | - | - |" in md and "min-max" in md
    assert "| roundabout | follower | curves | paper | 24 | 0.75 | 0.90 | 0.12 | 0.00 | 0.12 |" in md
    assert "| roundabout | follower | heldout_maps | heldout | 24 | 0.25 | 0.60 | - | - | - |" in md
    assert "| roundabout | emts | heldout_maps | 2 | 48 | 0.12 (0.00-0.25) | 0.50 |" in md
    drivers = (out / "drivers.md").read_text().splitlines()  # a row per driver, a column per map set
    assert drivers[0] == "| driver | roundabout: paper maps | roundabout: held-out maps | roundabout: maps ? |"
    assert drivers[2] == "| expert-aggressive | – | – | **0.50** / 0.80 / – / – / – |"
    assert drivers[3] == "| follower | **0.75** / 0.90 / 0.12 / 0.00 / 0.12 | **0.25** / 0.60 / – / – / – | – |"
    (tmp_path / "bad.json").write_text(json.dumps({"table": {}}))
    assert main(["figures", str(tmp_path / "res"), "--out", str(out), "--reference", str(tmp_path / "bad.json")]) != 0
    assert "neither" in capsys.readouterr().err


def test_a_grid_scenario_without_curves_keeps_its_column_and_its_drivers(tmp_path):
    """A scenario whose cells have no curve yet but whose references.json is in the grid's results
    still gets a figure column (the dashed best driver) and its rows in the tables."""
    import matplotlib.image

    _fake_run(tmp_path / "res" / "highway", "emts", "emts", "highway", [(0, 0.0, 0.2), (1000, 0.5, 0.8)])
    (tmp_path / "res" / "roundabout").mkdir()
    (tmp_path / "res" / "roundabout" / "references.json").write_text(json.dumps({"references": [
        {"scenario": "roundabout", "policy": "idm", "episodes": 24, "success_rate": 0.25, "completion_rate": 0.75,
         "maps": "paper"}]}))
    out = tmp_path / "fig"
    assert main(["figures", str(tmp_path / "res"), "--out", str(out)]) == 0
    rows = json.loads((out / "comparison.json").read_text())
    assert [(r["kind"], r["scenario"], r["algo"]) for r in rows] == [
        ("algorithm", "highway", "emts"), ("reference", "roundabout", "idm")]
    assert (out / "drivers.md").read_text().splitlines()[0] == "| driver | roundabout: paper maps |"
    height, width = matplotlib.image.imread(out / "comparison.png").shape[:2]
    assert width > height  # two columns of 4.2 x 3.2 in panels; one column alone is taller than wide


def test_policy_label_names_an_encoder_by_its_set():
    """A file's folder names the set; a shipped name (no folder) keeps the name that selects it."""
    from emts.experiments.references import policy_label

    assert policy_label("encoder:/x/src/emts/assets/experts/dagger/expert-normal.safetensors") == "encoder:dagger/expert-normal"
    assert policy_label("encoder:expert-normal") == "encoder:expert-normal"
    assert policy_label("follower") == "follower"
