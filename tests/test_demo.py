"""The main job, quick variant, end to end (engine needed)."""

import json

import pandas as pd

from rockpipe.cli import main


def test_quick_demo_writes_the_database_and_resumes(engine, tmp_path, capsys):
    assert main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    table = pd.read_csv(tmp_path / "impacts.csv")
    assert len(table) == 18 and set(table["alpha"]) == {0.0, 30.0, 60.0}
    assert (table["status"] == "ok").all()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n_impacts"] == 18 and summary["units"]["vy_re"] == "m/s"
    assert 0.1 < summary["sample"]["porosity"] < 0.3
    capsys.readouterr()
    # a second run reuses the bed and the database: nothing is recomputed
    assert main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    assert "(0 run now, 18 already done)" in capsys.readouterr().out
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "impacts.csv"), table)
