"""The report writer, its figures and hazard numbers, on small synthetic inputs (no engine, no Stan)."""

import base64
import json
import re

import numpy as np
import pytest

from rockpipe.demo import StageRecord
from rockpipe.errors import InputError
from rockpipe.report import Figure, HtmlReport, KeyValues, Note, Paragraph, Section, Table, fmt, png_data_uri
from rockpipe.report.figures import bed_figure, el1_figure, hazard_maps
from rockpipe.report.hazard import PAPER_EL1, distance_to_polyline, line_statistics, pass_frequency_limit, \
    table2_comparison
from rockpipe.report.main_job import summary_lines, write_report


def _png(path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1], [0, 1])
    fig.savefig(path, dpi=20)
    plt.close(fig)
    return path


def test_fmt_numbers_and_missing_values():
    assert fmt(None) == "-" and fmt(float("nan")) == "-" and fmt(float("inf")) == "-"
    assert fmt(12345) == "12,345"
    assert fmt(0.123456) == "0.123"
    assert fmt(1.5, unit="m") == "1.5 m"
    assert fmt(2.0e-7) == "2e-07"
    assert fmt(213456.0) == "213456"         # moderate numbers stay plain
    assert fmt(True) == "yes" and fmt("abc") == "abc"


def test_png_is_embedded_and_non_png_refused(tmp_path):
    p = _png(tmp_path / "a.png")
    uri = png_data_uri(p)
    assert uri.startswith("data:image/png;base64,")
    assert base64.b64decode(uri.split(",", 1)[1]) == p.read_bytes()
    (tmp_path / "b.png").write_text("not a png")
    with pytest.raises(InputError, match="figure"):
        png_data_uri(tmp_path / "b.png")
    with pytest.raises(InputError, match="existing PNG"):
        png_data_uri(tmp_path / "missing.png")


def test_html_is_self_contained_and_escaped(tmp_path):
    p = _png(tmp_path / "a.png")
    report = HtmlReport("T <b>", subtitle="s", summary=[Paragraph("<script>alert(1)</script>")],
                        sections=[Section("S1", [KeyValues([("height", 1.25, "m"), ("n", 3)]),
                                                 Table(["a", "b"], [[1.0, None], ["x&y", 2]]),
                                                 Note("careful", bad=True), Figure(p, "cap")], anchor="s1")])
    out = report.write(tmp_path / "r.html")
    text = out.read_text()
    assert "<script" not in text and "&lt;script&gt;" in text
    assert "T &lt;b&gt;" in text and "x&amp;y" in text
    assert "<td>1.25 m</td>" in text and '<td class="num">-</td>' in text
    assert text.count("data:image/png;base64,") == 1
    assert not re.search(r'(src|href)="(https?:)?//', text)        # nothing fetched from elsewhere
    assert 'class="note bad"' in text and 'href="#s1"' in text


def test_number_columns_align_right_and_text_columns_left():
    """A column of numbers (empty cells allowed) is marked ``num`` (right-aligned by the CSS); a column
    with any text is not, header included."""
    html = Table(["name", "value", "mixed"], [["a", 1.5, 2.0], ["b", None, "n/a"]]).html()
    assert '<th>name</th><th class="num">value</th><th>mixed</th>' in html
    assert '<td>a</td><td class="num">1.5</td><td>2</td>' in html
    assert '<td>b</td><td class="num">-</td><td>n/a</td>' in html
    assert '<td class="num">&lt; 1e-300</td>' in Table(["q"], [[0.5], ["< 1e-300"]]).html()   # a bound is a number
    assert "th.num, td.num { text-align: right" in HtmlReport("T").render()


def test_every_section_is_a_link_target_of_the_table_of_contents():
    """Sections without an anchor get one from their title; two of one title get distinct ids."""
    from rockpipe.report.html import slug
    report = HtmlReport("T", sections=[Section("Fit before and after", []), Section("Map", []),
                                       Section("Map", []), Section("Own", [], anchor="mine")])
    text = report.render()
    for target in ("fit-before-and-after", "map", "map-2", "mine"):
        assert f'<a href="#{target}">' in text and f'<section id="{target}">' in text
    assert slug("CDFs before and after") == "cdfs-before-and-after" and slug("!!") == "section"


def test_records_tables_png_bytes_lists_and_footer(tmp_path):
    """The blocks the validation and diagnosis reports are written with."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rockpipe.report.html import BulletList, figure_png

    t = Table.from_records([{"a": 1, "b": 0.5}, {"c": "x<y", "a": 2}], digits=4)
    assert t.columns == ["a", "b", "c"] and t.rows == [[1, 0.5, None], [2, None, "x<y"]]
    assert Table.from_records([{"a": 1, "b": 2}], ["b"]).rows == [[2]]
    assert fmt({"x": 0.123456, "y": 2}) == "x 0.123, y 2"
    fig, ax = plt.subplots(figsize=(1, 1))
    png = figure_png(fig)
    # rendered, then closed (other tests may leave figures of their own open)
    assert png.startswith(b"\x89PNG") and fig.number not in plt.get_fignums()
    with pytest.raises(InputError, match="figure"):
        Figure.from_png(b"not a png").html()
    report = HtmlReport("T", sections=[Section("S", [t, BulletList(["<a>", "b"]), Figure.from_png(png, alt="map")])],
                        footer=[Paragraph("seed 3")])
    text = report.render()
    assert "<td>x&lt;y</td>" in text and "<td>-</td>" in text and "<li>&lt;a&gt;</li>" in text
    assert base64.b64encode(png).decode("ascii") in text and 'alt="map"' in text
    assert text.index('<footer class="footer"><p>seed 3</p></footer>') > text.index("<h2>S</h2>")


def test_report_package_exports_bullet_list_and_figure_png(tmp_path):
    """Report writers import the blocks from ``rockpipe.report``: the list and the figure helper are there."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import rockpipe.report as report
    from rockpipe.report import html

    assert {"BulletList", "figure_png"} <= set(report.__all__)
    assert report.BulletList is html.BulletList and report.figure_png is html.figure_png
    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1], [1, 0])
    page = report.HtmlReport("Exports", sections=[report.Section("S", [
        report.BulletList(["first", "second & third"]),
        report.Figure.from_png(report.figure_png(fig, dpi=20), caption="a line")])])
    text = page.write(tmp_path / "page.html").read_text()
    assert "<ul><li>first</li><li>second &amp; third</li></ul>" in text
    img = re.search(r'<img alt="a line" src="data:image/png;base64,([A-Za-z0-9+/=]+)">', text)
    assert img and base64.b64decode(img.group(1)).startswith(b"\x89PNG\r\n\x1a\n")


def test_table_row_length_is_checked():
    with pytest.raises(InputError, match=r"rows\[1\]"):
        Table(["a", "b"], [[1, 2], [3]])


def test_line_statistics_on_known_values():
    crossed = np.array([True, False, True, True])
    h = np.array([1.0, np.nan, 2.0, 3.0])
    e = np.array([1000.0, np.nan, 2000.0, 6000.0])
    s = line_statistics(crossed, h, e)
    assert s["n_crossed"] == 3 and s["reach_probability"] == 0.75
    assert s["H_mean"] == pytest.approx(2.0) and s["H_sd"] == pytest.approx(1.0)      # ddof = 1
    assert s["Ec_mean"] == pytest.approx(3.0) and s["Ec_max"] == pytest.approx(6.0)   # kJ
    assert s["H_p50"] == pytest.approx(2.0)
    none = line_statistics(np.zeros(2, bool), np.full(2, np.nan), np.full(2, np.nan))
    assert none["reach_probability"] == 0.0 and none["H_mean"] is None
    with pytest.raises(InputError):
        line_statistics(crossed, h[:2], e)


def test_table2_comparison_ratios():
    rows = table2_comparison({"H_mean": 2.8, "H_sd": 1.1, "Ec_mean": 102.5, "Ec_sd": None})
    by = {(r["quantity"], r["statistic"]): r for r in rows}
    assert by[("H^max", "mean")]["ratio_to_experiments"] == pytest.approx(2.0)
    assert by[("H^max", "mean")]["experiments"] == PAPER_EL1["experiments"]["H_mean"]
    assert by[("Ec^max", "mean")]["ratio_to_experiments"] == pytest.approx(0.5)
    assert by[("Ec^max", "standard deviation")]["ratio_to_experiments"] is None
    assert by[("Ec^max", "mean")]["paper simulations"] == 213.0


def test_pass_frequency_limit_finds_the_farthest_cell():
    xc, yc = np.arange(10) + 0.5, np.arange(4) + 0.5
    f = np.zeros((4, 10))
    f[1, :7] = 0.5
    f[2, 8] = 0.005                          # below the level: not counted
    lim = pass_frequency_limit(f, xc, yc, origin=(0.5, 1.5), level=0.01)
    assert lim["distance"] == pytest.approx(6.0) and lim["x"] == pytest.approx(6.5) and lim["y"] == 1.5
    assert lim["n_cells"] == 7 and lim["area"] == pytest.approx(7.0) and lim["at_grid_edge"] is False
    f[1, 9] = 0.02                           # now the zone touches the downslope edge of the grid
    assert pass_frequency_limit(f, xc, yc, origin=(0.5, 1.5))["at_grid_edge"] is True
    assert pass_frequency_limit(f * 0, xc, yc, (0, 0))["distance"] is None
    with pytest.raises(InputError, match="level"):
        pass_frequency_limit(f, xc, yc, (0, 0), level=1.5)
    with pytest.raises(InputError, match="frequency"):
        pass_frequency_limit(f.T, xc, yc, (0, 0))


def test_distance_to_polyline():
    assert distance_to_polyline((0, 0), [[3, -1], [3, 1]]) == pytest.approx(3.0)
    assert distance_to_polyline((0, 5), [[3, -1], [3, 1]]) == pytest.approx(5.0)


def test_figures_write_pngs_and_check_inputs(tmp_path):
    rng = np.random.default_rng(0)
    b = bed_figure(rng.uniform(0, 5, 30), rng.uniform(0, 1, 30), np.full(30, 0.1), tmp_path / "bed.png",
                   impact_points=[1, 2, 3])
    e = el1_figure(rng.gamma(2, 0.7, 200), rng.gamma(2, 1e5, 200), tmp_path / "el1.png", reference=PAPER_EL1)
    grid = rng.random((4, 12))
    m = hazard_maps(0, 0, 5, 5, [("f", grid, "f [-]", True), ("h", grid * 2, "h [m]", False)],
                    tmp_path / "maps.png", contour=[np.array([[0, 0], [10, 10]])], lines=[("EL1", np.array([[30, 0], [30, 20]]))],
                    release=np.array([[5.0, 10.0]]))
    for p in (b, e, m):
        assert p.read_bytes().startswith(b"\x89PNG")
    again = el1_figure(rng.gamma(2, 0.7, 5), rng.gamma(2, 1e5, 5), tmp_path / "el1b.png")
    assert again.is_file()
    with pytest.raises(InputError, match="bed"):
        bed_figure([1, 2], [1], [0.1, 0.1], tmp_path / "x.png")
    with pytest.raises(InputError, match="layers"):
        hazard_maps(0, 0, 1, 1, [("a", grid, "", False), ("b", grid[:2], "", False)], tmp_path / "y.png")


def _synthetic_stages():
    el1 = {"line": "EL1", "n_boulders": 100, "n_crossed": 80, "reach_probability": 0.8,
           "distance_from_release": 145.8, "H_mean": 1.6, "H_sd": 0.9, "H_p50": 1.2, "H_p95": 3.3, "H_p99": 4.4,
           "H_max": 5.0, "Ec_mean": 250.0, "Ec_sd": 150.0, "Ec_p50": 210.0, "Ec_p95": 560.0, "Ec_p99": 700.0,
           "Ec_max": 800.0}
    traj = {"scenario": "/x/scenarios/vaujany/scenario.toml", "n_boulders": 100, "seed": 2006, "engine": "numba",
            "simulate_seconds": 1.0, "volume": ["normal", 0.8, 0.15], "fall_height": 5.0,
            "boulder_radius": {"mean": 0.57, "p1": 0.45, "p99": 0.66},
            "soils": {"1": {"R_m": 0.25, "grain_shape": "sphere"}},
            "law": {"source": "demo fit (one-node stand-in)", "substitute": True, "note": "STAND-IN NOTE"},
            "n_clamped": 12, "end_reasons": {"stopped": 90, "left_terrain": 10}, "n_impacts": 5000,
            "runout_stopped": {"p5": 100.0, "p50": 200.0, "p95": 300.0, "max": 400.0}, "lines": [el1], "el1": el1,
            "table2": table2_comparison(el1), "table2_reference": PAPER_EL1,
            "pass_frequency_limit": {"level": 0.01, "n_cells": 40, "distance": 310.0, "x": 320.0, "y": 50.0,
                                     "area": 1000.0}, "run_folder": "trajectories"}
    fit = {"n_impacts": 270, "n_points": 10, "grain_shape": "disc", "rb_rm": 1.0, "porosity": 0.164,
           "diagnostics": {"diagnostics_ok": True, "rhat": 1.004, "ess_bulk": 2400.0, "ess_tail": 1700.0,
                           "divergences": 0, "failures": []},
           "R": {"vx": {"median_R": 0.98, "min_R": 0.5, "share_above": 0.8, "ok": True},
                 "vy": {"median_R": 0.90, "min_R": 0.4, "share_above": 0.6, "ok": True}},
           "R_threshold": 0.85, "simplified_ok": True,
           "coefficients": [{"name": "a_xx", "mean": 0.5, "q5": 0.4, "q95": 0.6, "s_mean": 0.1}]}
    diag = {"available": False, "message": "diagnosis: not available in this version"}
    return {"fit": fit, "trajectories": traj, "diagnosis": diag}


def test_summary_states_the_key_numbers():
    lines = summary_lines(_synthetic_stages())
    text = " ".join(lines)
    assert "80.0 % of the boulders reach EL1 (146 m from the release" in text
    assert "1.20 / 3.30 / 4.40 m" in text and "210 / 560 / 700 kJ" in text
    assert "1.4 +- 1.1 m measured" in text and "205 +- 169 kJ measured" in text
    assert "1 % pass-frequency limit" in text and "310 m from the release" in text and "beyond EL1" in text
    assert "STAND-IN NOTE" in text
    assert "diagnostics passed" in text and "vx 0.98" in text and "is acceptable" in text
    assert "diagnosis: not available in this version" in text and "edge of the terrain model" not in text
    stages = _synthetic_stages()
    stages["fit"]["diagnostics"]["diagnostics_ok"] = False
    stages["trajectories"]["pass_frequency_limit"].update(distance=100.0, at_grid_edge=True)
    stages["diagnosis"] = {"available": True, "n_recorded": 200, "verdict": "missing_physics",
                           "mechanism": "zone_dissipation", "location": "zone 1", "found_hidden_effect": True,
                           "hidden": {"mechanism": "zone_dissipation", "location": "zone 1", "value": 0.15}}
    text = " ".join(summary_lines(stages))
    assert "diagnostics FAILED" in text and "short of EL1" in text and "edge of the terrain model" in text
    assert "verdict missing_physics, named zone_dissipation at zone 1 - the hidden effect was found" in text


def test_write_report_html_and_json_agree(tmp_path):
    for name in ("bed.png", "figure7.png", "el1_table2.png", "hazard_maps.png"):
        _png(tmp_path / name)
    stages = _synthetic_stages()
    stages["sample"] = {"grain_shape": "disc", "porosity": 0.164, "seed": 1, "n_points": 10}
    stages["campaign"] = {"n_impacts": 270, "status_counts": {"ok": 270}, "grid": {"speed": [5.0]},
                          "by_angle": {"columns": ["alpha", "v"], "rows": [[0.0, 1.0]]}}
    records = {n: StageRecord(n, "done" if n != "diagnosis" else "unavailable", {}, {}, d, 1.5, "2026-01-01T00:00:00Z")
               for n, d in stages.items()}
    records["fit"].reused = True
    html_path, json_path, lines = write_report(tmp_path, mode="quick", records=records,
                                               provenance={"rockpipe_version": "0", "seeds": {"sample": 1},
                                                           "packages": {"numpy": "1"}}, wall_time=3.0)
    html = html_path.read_text()
    payload = json.loads(json_path.read_text())
    assert payload["summary"] == lines and payload["stages"]["trajectories"]["data"]["el1"]["reach_probability"] == 0.8
    assert payload["stages"]["fit"]["reused_in_this_run"] is True
    assert html.index("Summary") < html.index("Soil sample")           # the summary opens the report
    assert html.count("data:image/png;base64,") == 4
    assert "stand-in" in html and "not available in this version" in html and "reused" in html
    assert "<script" not in html
    # a missing figure is reported, not a crash
    (tmp_path / "figure7.png").unlink()
    html_path, _, _ = write_report(tmp_path, mode="quick", records=records, provenance={}, wall_time=1.0)
    assert "figure figure7.png is missing" in html_path.read_text()


def _capture_figures(monkeypatch):
    """Keep the matplotlib figures the diagnosis report draws instead of encoding them."""
    import rockpipe.diagnose.report as rep
    figures = []
    monkeypatch.setattr(rep, "figure_png", lambda fig, dpi=90: figures.append(fig) or b"png")
    return figures


def test_the_residual_figure_has_one_panel_per_covariate_and_both_models(monkeypatch):
    """Strata of different covariates never share an axis; "all" has no place along one; each panel
    draws the baseline's and the fitted model's residuals of the quantities located there."""
    import pandas as pd

    import rockpipe.diagnose.report as rep
    figures = _capture_figures(monkeypatch)
    rows = [("vt_out", "alpha_in in [25, 35)", 30.0, 3.5), ("vt_out", "alpha_in in [35, 55)", 45.0, 1.0),
            ("vn_out", "alpha_in in [25, 35)", 30.0, -4.0), ("vn_out", "v_in in [4, 6.6)", 5.3, -2.0),
            ("vn_out", "v_in in [6.6, 9.2)", 7.9, -1.0), ("e_n", "all", float("nan"), -2.5)]
    before = pd.DataFrame(rows, columns=["quantity", "where", "position", "z"])
    after = before.assign(z=before["z"] / 5)
    assert rep._residual_figure({"table_before": before, "table_after": after}, "s") == b"png"
    fig = figures[-1]
    axes = [ax for ax in fig.axes if ax.get_xlabel()]
    assert [ax.get_xlabel() for ax in axes] == [rep.PANEL_LABELS["alpha_in"], rep.PANEL_LABELS["v_in"]]
    # the alpha panel: vt_out and vn_out, before and after (4 curves, plus the 3 reference lines)
    data_lines = [[ln for ln in ax.get_lines() if len(ln.get_xdata()) and ln.get_xdata()[0] not in (0, 1)]
                  for ax in axes]
    assert len(axes[0].get_lines()) == 4 + 3 and len(axes[1].get_lines()) == 2 + 3
    assert sorted(float(x) for ln in data_lines[1] for x in ln.get_xdata()) == [5.3, 5.3, 7.9, 7.9]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["vt_out", "vn_out", "baseline", "fitted"]            # e_n ("all") is not drawn
    only_all = before[before["where"] == "all"]
    assert rep._residual_figure({"table_before": only_all}, "s") is None


def test_the_map_numbers_its_zones_keeps_line_labels_inside_and_draws_the_named_area(monkeypatch):
    from types import SimpleNamespace

    import pandas as pd

    import rockpipe.diagnose.report as rep
    figures = _capture_figures(monkeypatch)
    xc, yc = np.linspace(0.0, 100.0, 21), np.linspace(0.0, 50.0, 11)
    zones = np.where(xc[None, :] < 50.0, 1.0, 2.0) * np.ones((len(yc), 1))
    grid = lambda data: SimpleNamespace(spec=SimpleNamespace(centres=lambda: (xc, yc)), data=data)  # noqa: E731
    level = SimpleNamespace(dem=grid(100.0 - xc[None, :] + 0 * yc[:, None]), zones=SimpleNamespace(raster=grid(zones)),
                            line_names=["L1"], line_points=[[(70.0, -5.0), (70.0, 80.0)]], _origin=(5.0, 25.0))
    stops = lambda x: SimpleNamespace(stops=pd.DataFrame({"x": x, "y": [20.0] * len(x)}))  # noqa: E731
    polygon = ((40.0, 0.0), (60.0, 0.0), (60.0, 50.0), (40.0, 50.0))
    samples = {"observed": stops([80.0, 85.0]), "baseline": stops([90.0, 95.0, 97.0]), "fitted": stops([82.0]),
               "candidate": SimpleNamespace(mechanism="forest", spec={"polygon": polygon})}
    assert rep._map_figure(level, samples, None) == b"png"
    ax = figures[-1].axes[0]
    texts = {t.get_text(): t for t in ax.texts}
    assert {"zone 1", "zone 2"} <= set(texts)
    x, y = texts["L1"].xy                                  # the line's upper end (y 80) clipped to the terrain
    assert 0.0 <= x <= 100.0 and 0.0 <= y <= 50.0
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"baseline stops", "fitted-model stops", "recorded stops", "release", "forest area"} <= set(legend)
    assert (ax.get_xlim(), ax.get_ylim()) == ((0.0, 100.0), (0.0, 50.0))
