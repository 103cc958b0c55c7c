"""The main job: the quick variant end to end (engine needed), and its bookkeeping (no engine)."""

import json

import numpy as np
import pandas as pd
import pytest

from rockpipe.bounce_law_choice import choose_bounce_law, covers, library_range, needed_rb_rm, relabel_zones, \
    volume_to_radius
from rockpipe.cli import main
from rockpipe.demo import DemoPlan, StageRunner, check_record, load_record
from rockpipe.errors import InputError


def test_quick_demo_runs_every_stage_writes_the_report_and_resumes(engine, tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    first = capsys.readouterr().out
    table = pd.read_csv(out / "impacts.csv")
    assert len(table) == 4 * 3 * 3 * 2 and set(table["alpha"]) == {0.0, 30.0, 60.0}
    assert (table["status"] == "ok").all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_impacts"] == 72 and summary["units"]["vy_re"] == "m/s"
    assert 0.1 < summary["sample"]["porosity"] < 0.3

    report = json.loads((out / "report.json").read_text())
    stages = report["stages"]
    assert report["stage_order"] == ["sample", "campaign", "fit", "trajectories", "diagnosis"]
    assert set(stages) == set(report["stage_order"])
    fit = stages["fit"]["data"]
    assert fit["n_impacts"] == 72 and len(fit["coefficients"]) == 9 and set(fit["R"]) == {"vx", "vy", "Rw"}
    assert fit["diagnostics"]["rhat"] > 1.0 and fit["diagnostics"]["ess_bulk"] > 0
    traj = stages["trajectories"]["data"]
    assert traj["n_boulders"] == 1000 and traj["seed"] == 2006
    assert traj["law"]["source"].startswith(("demo fit", "shipped library"))
    # the report's EL1 numbers are those of the run folder's own summary, written independently
    lines = pd.read_csv(out / "trajectories" / "lines_summary.csv").set_index("line")
    el1 = traj["el1"]
    assert el1["line"] == "EL1"
    assert el1["reach_probability"] == pytest.approx(lines.loc["EL1", "fraction"])
    if el1["n_crossed"]:
        assert el1["H_mean"] == pytest.approx(lines.loc["EL1", "H_max_mean"])
        assert el1["Ec_p95"] == pytest.approx(lines.loc["EL1", "Ec_max_p95"] / 1e3)
    assert stages["diagnosis"]["status"] in ("done", "unavailable")
    if stages["diagnosis"]["status"] == "unavailable":
        assert "not available in this version" in stages["diagnosis"]["data"]["message"]
    html = (out / "report.html").read_text()
    assert html.index("Summary") < html.index("Soil sample")
    assert html.count("data:image/png;base64,") >= 4 and "<script" not in html
    assert "reach EL1" in html or "No boulder reaches EL1" in html
    assert report["summary"] and report["provenance"]["seeds"]["sample"] == 1
    assert "[6/6] report" in first

    # a second run reuses every stage: nothing is recomputed
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    second = capsys.readouterr().out
    assert second.count("up to date") == 5, second
    pd.testing.assert_frame_equal(pd.read_csv(out / "impacts.csv"), table)

    # a damaged output is noticed; only its stage (and what follows) reruns, with the same numbers
    (out / "el1_table2.png").unlink()
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    third = capsys.readouterr().out
    assert "recomputing, output el1_table2.png is missing" in third
    assert third.count("up to date") == 4, third
    again = json.loads((out / "report.json").read_text())["stages"]["trajectories"]["data"]
    assert again["el1"] == el1 and again["end_reasons"] == traj["end_reasons"]

    # another mode in the same folder is refused with a clear message
    assert main(["demo", "--out", str(out)]) == 2
    assert "--out" in capsys.readouterr().err


def test_plan_sizes_and_bad_options():
    quick, default, full = (DemoPlan.for_mode(m) for m in ("quick", "default", "full"))
    assert quick.n_impacts == 72 and quick.n_boulders == 1000
    assert default.n_impacts == 270 and default.n_boulders is None          # the scenario's 10,000
    assert full.n_impacts == 100 * 5 * 6 * 5 and full.width_ratio == 150.0
    assert DemoPlan.for_mode("default", boulders=50).n_boulders == 50
    for kwargs, name in (({"mode": "huge"}, "mode"), ({"seed": -1}, "--seed"), ({"boulders": 0}, "--boulders"),
                         ({"trajectory_seed": -3}, "--trajectory-seed")):
        with pytest.raises(InputError, match=name):
            DemoPlan.for_mode(**{"mode": "quick", **kwargs})


def test_stage_runner_reuses_checks_outputs_and_keys(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        p = tmp_path / "a.txt"
        p.write_text(f"run {len(calls)}")
        return {"value": float("nan"), "n": len(calls)}, [p], "done"

    runner = StageRunner(tmp_path, say=lambda m: None)
    rec = runner.run("sample", {"k": 1}, compute, label="x")
    assert rec.data == {"value": None, "n": 1} and not rec.reused      # NaN stored as null
    assert runner.run("sample", {"k": 1}, compute, label="x").reused and len(calls) == 1
    assert "inputs changed (k)" in check_record(tmp_path, load_record(tmp_path, "sample"), {"k": 2})
    (tmp_path / "a.txt").write_text("edited")
    assert "was modified" in check_record(tmp_path, load_record(tmp_path, "sample"), {"k": 1})
    rec = runner.run("sample", {"k": 1}, compute, label="x")
    assert not rec.reused and rec.data["n"] == 2
    assert check_record(tmp_path, None, {}) == "not run yet"


def test_bounce_law_coverage_rules():
    from rockpipe.trajectory.zones import Release, SoilParams

    rel = Release(points=np.array([[0.0, 0.0]]), volume=("fixed", 0.8))
    need = needed_rb_rm({1: SoilParams(0.25, "sphere"), 2: SoilParams(0.5, "sphere")}, rel)
    r = float(volume_to_radius(0.8))
    assert need == {"sphere": (pytest.approx(r / 0.5), pytest.approx(r / 0.25))}
    index = {"a": {"grain_shape": "sphere", "rb_rm": 1.0}, "b": {"grain_shape": "sphere", "rb_rm": 3.0},
             "c": {"grain_shape": "disc", "rb_rm": 1.0}}
    assert library_range(index, "sphere") == (1.0, 3.0) and library_range(index, "clump") is None
    assert covers(index, need)
    assert not covers(index, {"sphere": (0.5, 2.0)}) and not covers(index, {"clump": (1.0, 1.0)})
    assert not covers({"c": index["c"]}, need)


def _fake_library(folder, entries):
    """A posterior library folder with tiny synthetic fits: entries = [(config_id, shape, rb_rm, M_a mean)]."""
    import arviz as az

    from rockpipe.bouncing.simulate import COEFFICIENTS
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    index = {}
    for cid, shape, rb, mean in entries:
        M = mean + 0.01 * rng.standard_normal((1, 20, 9))
        S = np.broadcast_to(np.eye(9) * 1e-4, (1, 20, 9, 9)).copy()
        idata = az.from_dict(posterior={"M_a": M, "Sigma_a": S},
                             coords={"coefficient": list(COEFFICIENTS), "coefficient2": list(COEFFICIENTS)},
                             dims={"M_a": ["coefficient"], "Sigma_a": ["coefficient", "coefficient2"]})
        name = cid.replace("/", "__") + ".nc"
        idata.to_netcdf(str(folder / name), engine="h5netcdf")
        index[cid] = {"config_id": cid, "grain_shape": shape, "rb_rm": rb, "porosity": 0.16, "file": name,
                      "diagnostics_ok": True}
    (folder / "index.json").write_text(json.dumps({"version": 1, "entries": index}))
    return folder


def test_bounce_law_choice_prefers_a_covering_posterior(tmp_path):
    from rockpipe.trajectory.zones import SoilParams, Zones

    soils = {1: SoilParams(0.25, "sphere", {"porosity": 0.2})}
    needed = {"sphere": (1.9, 2.6)}
    fit = _fake_library(tmp_path / "fit", [("s/Rb1", "disc", 1.0, 0.1)])
    # nothing shipped: the demo's fit stands in as one node under the scenario's shape
    law, shapes, info = choose_bounce_law(fit, soils, needed, None)
    assert info["substitute"] and info["source"].startswith("demo fit") and shapes == {"sphere": "sphere"}
    assert law.shapes == ("sphere",) and law.rb_rm_range("sphere") == (1.0, 1.0)
    assert "no library is shipped" in info["note"]
    # a shipped library of discs over 1-3: the sphere soil uses its disc posterior (2D analogue), not clamped
    shipped = _fake_library(tmp_path / "shipped", [("d/Rb1", "disc", 1.0, 0.2), ("d/Rb3", "disc", 3.0, 0.3)])
    law, shapes, info = choose_bounce_law(fit, soils, needed, shipped)
    assert info["source"] == "shipped library" and info["covers"] and shapes == {"sphere": "disc"}
    assert law.rb_rm_range("disc") == (1.0, 3.0) and "2D DEM analogue" in info["note"]
    assert not info["substitute"] and info["analogue"] == {"sphere": "disc"}
    zones = relabel_zones(Zones(None, soils), shapes)
    assert list(zones.grain_shape) == ["disc"] and zones.mean_radius[0] == 0.25
    A = law.draw_A(np.array([0.5]), zones.grain_shape, np.array([2.0]), np.random.default_rng(1))
    assert A[0, 0, 0] == pytest.approx(0.25, abs=0.05)          # halfway between the nodes' means
    # a shipped library without the shape (nor an analogue) falls back to the stand-in
    clumps = _fake_library(tmp_path / "clumps", [("c/Rb1", "clump", 1.0, 0.2)])
    _, _, info = choose_bounce_law(fit, soils, needed, clumps)
    assert info["substitute"] and "has no posterior for these grains" in info["note"]
