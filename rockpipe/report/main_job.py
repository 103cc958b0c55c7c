"""The main job's report: ``report.json`` (the numbers) and ``report.html`` (the same, readable).

:func:`summary_lines` turns the stages' numbers into the sentences a hazard engineer reads first;
:func:`build_report` lays out the HTML (summary, then one section per stage with its figures, then
timings, seeds and versions); :func:`write_report` writes both files. All three take the stage
records' ``data`` dicts (see :mod:`rockpipe.demo`), so they run on synthetic inputs too.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from .html import Figure, HtmlReport, KeyValues, Link, Note, Paragraph, Section, Table, fmt

REPORT_HTML = "report.html"
REPORT_JSON = "report.json"
STAGE_TITLES = {"sample": "Soil sample (DEM)", "campaign": "Impact campaign (DEM)",
                "fit": "Stochastic bouncing model (Stan)", "trajectories": "Trajectories and hazard maps",
                "diagnosis": "Diagnosis against recordings", "report": "Report"}


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _num(v, digits=3, unit=""):
    return fmt(v, digits, unit)


def _int(v) -> str:
    return "-" if v is None else f"{v:.0f}"


COMPONENT_ORDER = ("vx", "vy", "Rw")


def _ordered(r: dict) -> list:
    """R rows in the order v_x, v_y, R_b omega (the JSON round trip sorts keys)."""
    return sorted(r.items(), key=lambda kv: COMPONENT_ORDER.index(kv[0]) if kv[0] in COMPONENT_ORDER else 99)


def summary_lines(stages: dict) -> list[str]:
    """The report's opening sentences from ``{stage name: data dict}`` (missing stages are skipped)."""
    lines = []
    t = stages.get("trajectories")
    fit = stages.get("fit")
    camp = stages.get("campaign")
    if t:
        vol = t.get("volume") or []
        vtext = (f"{vol[1]:g} +- {vol[2]:g} m^3 ({vol[0]})" if len(vol) == 3 else
                 f"{vol[1]:g} m^3" if len(vol) == 2 else "?")
        soils = "; ".join(f"{s['grain_shape']} grains, R_m = {s['R_m']:g} m" for s in t.get("soils", {}).values())
        lines.append(f"Simulated {t['n_boulders']:,} rockfall trajectories (seed {t['seed']}) on "
                     f"{Path(t['scenario']).parent.name}/{Path(t['scenario']).name}: boulders of {vtext}, "
                     f"radius {t['boulder_radius']['p1']:.2f}-{t['boulder_radius']['p99']:.2f} m, "
                     f"{t.get('fall_height', 0):g} m free fall; soil {soils}.")
        law = t.get("law", {})
        lines.append(f"Bounce law: {law.get('source', '?')}"
                     + (f" ({law['description']})" if law.get("description") else "") + ". "
                     + (law.get("note", "") if law.get("substitute") or law.get("analogue") or
                        law.get("covers") is False else ""))
        el1 = t.get("el1")
        if el1:
            d = el1.get("distance_from_release")
            where = f" ({d:.0f} m from the release, horizontally)" if d is not None else ""
            if el1["n_crossed"]:
                lines.append(
                    f"{_pct(el1['reach_probability'])} of the boulders reach {el1['line']}{where}. There the "
                    f"passing height H^max is {el1['H_p50']:.2f} / {el1['H_p95']:.2f} / {el1['H_p99']:.2f} m "
                    f"(median / 95th / 99th percentile) and the kinetic energy Ec^max {el1['Ec_p50']:.0f} / "
                    f"{el1['Ec_p95']:.0f} / {el1['Ec_p99']:.0f} kJ.")
                ref = t.get("table2_reference", {})
                exp, sim = ref.get("experiments"), ref.get("paper simulations")
                if exp and sim:
                    lines.append(
                        f"Against the paper's Table 2 at EL1 (mean +- sd): H^max {el1['H_mean']:.2f} +- "
                        f"{el1['H_sd']:.2f} m here, {exp['H_mean']:.1f} +- {exp['H_sd']:.1f} m measured, "
                        f"{sim['H_mean']:.1f} +- {sim['H_sd']:.1f} m simulated in the paper; Ec^max "
                        f"{el1['Ec_mean']:.0f} +- {el1['Ec_sd']:.0f} kJ here, {exp['Ec_mean']:g} +- "
                        f"{exp['Ec_sd']:g} kJ measured, {sim['Ec_mean']:g} +- {sim['Ec_sd']:g} kJ in the paper.")
            else:
                lines.append(f"No boulder reaches {el1['line']}{where}.")
        lim = t.get("pass_frequency_limit") or {}
        if lim.get("distance") is not None:
            rel = ""
            if el1 and el1.get("distance_from_release") is not None:
                rel = (" - beyond " if lim["distance"] > el1["distance_from_release"] else " - short of ") + el1["line"]
            edge = (" - the edge of the terrain model: the 1 % zone goes on beyond the modelled area"
                    if lim.get("at_grid_edge") else "")
            lines.append(f"The {100 * lim['level']:g} % pass-frequency limit (red contour on the maps) reaches "
                         f"{lim['distance']:.0f} m from the release, at x = {lim['x']:.0f} m, y = {lim['y']:.0f} m"
                         f"{edge}{rel}; {lim['n_cells']} cells ({lim['area']:.0f} m^2) lie inside it.")
        elif lim:
            lines.append(f"No cell reaches a pass frequency of {100 * lim['level']:g} %.")
        ends = t.get("end_reasons", {})
        ro = t.get("runout_stopped")
        if ends:
            n = max(t["n_boulders"], 1)
            lines.append(f"End of the trajectories: {_pct(ends.get('stopped', 0) / n)} stopped on the slope"
                         + (f" (runout p50 {ro['p50']:.0f} m, p95 {ro['p95']:.0f} m)" if ro else "")
                         + f", {_pct(ends.get('left_terrain', 0) / n)} left the terrain model.")
    if fit:
        dg = fit.get("diagnostics", {})
        r = fit.get("R", {})
        rtext = ", ".join(f"{c} {v['median_R']:.2f}" for c, v in _ordered(r))
        lines.append(
            f"Bounce model: fitted to {fit.get('n_impacts')} DEM impacts on {fit.get('n_points')} impact points "
            f"({fit.get('grain_shape')} grains, R_b/R_m = {fit.get('rb_rm')}, porosity {_num(fit.get('porosity'))}); "
            f"sampler diagnostics {'passed' if dg.get('diagnostics_ok') else 'FAILED'} (max R-hat "
            f"{_num(dg.get('rhat'), 4)}, min bulk / tail ESS {_int(dg.get('ess_bulk'))} / "
            f"{_int(dg.get('ess_tail'))}, {dg.get('divergences')} divergences); R coefficient, median over "
            f"points: {rtext} - the simplified model (paper eq. 11, R > {fit.get('R_threshold', 0.85):g}) is "
            f"{'acceptable' if fit.get('simplified_ok') else 'NOT acceptable'} by the paper's criterion.")
    elif camp:
        lines.append(f"{camp['n_impacts']} DEM impacts computed; the bouncing model was not fitted.")
    d = stages.get("diagnosis")
    if d is not None:
        if not d.get("available"):
            lines.append(d.get("message", "diagnosis: not available in this version"))
        else:
            h = d.get("hidden") or {}
            lines.append(f"Diagnosis (issue 6) of {d.get('n_recorded')} synthetic recordings made with a hidden "
                         f"{h.get('mechanism')} ({h.get('value')}) in {h.get('location')}: verdict "
                         f"{d.get('verdict')}, named {d.get('mechanism')} at {d.get('location')} - the hidden "
                         f"effect was {'found' if d.get('found_hidden_effect') else 'NOT found'}.")
    return lines


def _stage_table(records: dict) -> Table:
    rows = []
    for name, rec in records.items():
        rows.append([STAGE_TITLES.get(name, name), rec.status, "reused" if rec.reused else "computed now",
                     rec.seconds, rec.finished])
    return Table(["stage", "status", "this run", "compute time [s]", "finished (UTC)"], rows,
                 caption="Stages (a rerun skips a stage whose inputs and outputs are unchanged)")


def _figure(folder: Path, name: str, caption: str) -> list:
    p = folder / name
    return [Figure(p, caption)] if p.is_file() else [Note(f"figure {name} is missing")]


def _sample_section(d: dict, folder: Path) -> Section:
    kv = KeyValues([("grain shape", d.get("grain_shape")), ("mean grain radius R_m", d.get("mean_radius"), "m"),
                    ("bed width", d.get("width"), "m"), ("bed depth", d.get("depth"), "m"),
                    ("porosity (2D)", d.get("porosity")), ("grains", d.get("n_grains")),
                    ("mass ratio m_max/m_min", d.get("mass_ratio")), ("time step", d.get("timestep"), "s"),
                    ("generation friction", d.get("generation_friction_deg"), "deg"),
                    ("impact points", d.get("n_points")), ("seed", d.get("seed")),
                    ("engine", (d.get("engine") or {}).get("engine_version"))])
    return Section(STAGE_TITLES["sample"], [Paragraph("A bed of discs built by gravity deposition in LAMMPS "
                                                      "(paper section 2.1)."), kv]
                   + _figure(folder, "bed.png", "The settled bed and the impact points."), anchor="sample")


def _campaign_section(d: dict) -> Section:
    g = d.get("grid", {})
    kv = KeyValues([("impacts", d.get("n_impacts")), ("status", json.dumps(d.get("status_counts"))),
                    ("impact points", d.get("n_points")), ("R_b/R_m", d.get("radius_ratio")),
                    ("incident speeds V_in", ", ".join(f"{v:g}" for v in g.get("speed", [])), "m/s"),
                    ("incident angles alpha_in", ", ".join(f"{v:g}" for v in g.get("angle_deg", [])), "deg"),
                    ("incident spins omega_in", ", ".join(f"{v:g}" for v in g.get("spin", [])), "rad/s")])
    ba = d.get("by_angle") or {}
    blocks = [Paragraph("Boulder impacts on the bed, every impact point x every incident condition "
                        "(paper section 3.1, a slice of Table 2)."), kv]
    if ba.get("rows"):
        blocks.append(Table(ba["columns"], ba["rows"], caption="Reflected generalised velocity [m/s] by "
                                                               "incident angle (ok impacts)"))
    return Section(STAGE_TITLES["campaign"], blocks, anchor="campaign")


def _fit_section(d: dict, folder: Path) -> Section:
    dg = d.get("diagnostics", {})
    kv = KeyValues([("model", d.get("model")), ("configuration", d.get("config_id")),
                    ("impacts / points", f"{d.get('n_impacts')} / {d.get('n_points')}"),
                    ("NUTS", f"{d.get('chains')} chains x ({d.get('warmup')} warm-up + {d.get('draws')} draws), "
                             f"seed {d.get('seed')}"),
                    ("backend", f"{d.get('backend_version') or d.get('backend')} (Stan {d.get('stan_version')})"),
                    ("diagnostics", "passed" if dg.get("diagnostics_ok") else "FAILED"),
                    ("max R-hat (split, rank-normalised)", _num(dg.get("rhat"), 4)),
                    ("min bulk ESS", dg.get("ess_bulk")), ("min tail ESS", dg.get("ess_tail")),
                    ("divergences", dg.get("divergences")),
                    ("share of draws at max tree depth", dg.get("treedepth_saturation")),
                    ("fit time", d.get("fit_seconds"), "s")], caption="Fit and sampler diagnostics")
    blocks = [Paragraph("vec(A_p) ~ N(M_a, Sigma_a) per impact point, V_re = A_p V_in + noise (paper "
                        "sections 3.2-3.4), fitted with A_p integrated out."), kv]
    if dg.get("failures"):
        blocks.append(Note("Failed checks: " + "; ".join(dg["failures"]), bad=True))
    coef = d.get("coefficients") or []
    if coef:
        blocks.append(Table(["coefficient", "m_i (posterior mean)", "5 %", "95 %", "s_i = sqrt(Sigma_a,ii)"],
                            [[c["name"], c["mean"], c["q5"], c["q95"], c["s_mean"]] for c in coef],
                            caption="Mean operator M_a and spread s_i of the coefficients of A [-]"))
    r = d.get("R") or {}
    if r:
        blocks.append(Table(["component", "median R", "min R", "share of points above", "ok"],
                            [[c, v["median_R"], v["min_R"], v["share_above"], v["ok"]] for c, v in _ordered(r)],
                            caption=f"R coefficient per component (share of the variance of V_re explained by "
                                    f"A_p V_in; paper criterion R > {d.get('R_threshold', 0.85):g})"))
    blocks += _figure(folder, "figure7.png", "Paper Figure 7: posterior predictive distribution of each a_i "
                                             "for a new impact point.")
    return Section(STAGE_TITLES["fit"], blocks, anchor="fit")


def _trajectory_section(d: dict, folder: Path) -> Section:
    law = d.get("law", {})
    blocks = [Paragraph(f"{d['n_boulders']:,} boulders on {d['scenario']} (paper section 4.2), seed {d['seed']}, "
                        f"engine {d.get('engine')}, simulated in {d.get('simulate_seconds')} s.")]
    blocks.append(Note(f"Bounce law: {law.get('source')}"
                       + (f" ({law['description']})" if law.get("description") else "")
                       + f". {law.get('note', '')} Library folder: {law.get('library')}.",
                       bad=bool(law.get("substitute"))))
    if d.get("n_clamped"):
        blocks.append(Note(f"{d['n_clamped']:,} impacts had their R_b/R_m clamped to the fitted range of the law."))
    if d.get("energy_cap"):
        blocks.append(Note(f"Energy cap on: {d.get('n_capped', 0):,} bounces whose draw of A would have left with "
                           f"more kinetic energy than they came in with were scaled back to the incoming energy "
                           f"(the paper's law has no cap; the scenario key [simulation] energy_cap = false "
                           f"switches it off)."))
    if d.get("energy_gain_share"):
        blocks.append(Note(f"{100 * d['energy_gain_share']:.1f} % of the bounces drawn from the law (rolling hops "
                           f"excluded) left with more kinetic energy than they came in with: the linear operator "
                           f"A is drawn per impact from N(M_a, Sigma_a), which does not bound the energy; a wide "
                           f"posterior (few impact points) makes such draws frequent and the heights and energies "
                           f"downslope large.", bad=d["energy_gain_share"] > 0.05))
    lim = d.get("pass_frequency_limit") or {}
    ro = d.get("runout_stopped") or {}
    blocks.append(KeyValues([("end reasons", json.dumps(d.get("end_reasons"))), ("impacts", d.get("n_impacts")),
                             ("runout of stopped boulders p50 / p95 / max",
                              f"{fmt(ro.get('p50'))} / {fmt(ro.get('p95'))} / {fmt(ro.get('max'))}", "m"),
                             (f"{100 * lim.get('level', 0.01):g} % limit: distance from release",
                              lim.get("distance"), "m"),
                             (f"{100 * lim.get('level', 0.01):g} % limit: farthest cell (x, y)",
                              f"({fmt(lim.get('x'))}, {fmt(lim.get('y'))})", "m"),
                             (f"area above {100 * lim.get('level', 0.01):g} %", lim.get("area"), "m^2")]))
    rows = [[s["line"], s.get("distance_from_release"), s["n_crossed"], s["reach_probability"], s["H_mean"],
             s["H_sd"], s["H_p50"], s["H_p95"], s["H_p99"], s["Ec_mean"], s["Ec_sd"], s["Ec_p50"], s["Ec_p95"],
             s["Ec_p99"]] for s in d.get("lines", [])]
    if rows:
        blocks.append(Table(["line", "distance [m]", "crossings", "reach probability", "H mean [m]", "H sd",
                             "H p50", "H p95", "H p99", "Ec mean [kJ]", "Ec sd", "Ec p50", "Ec p95", "Ec p99"],
                            rows, caption="Evaluation lines: passing height H^max [m] and kinetic energy Ec^max "
                                          "[kJ] of the boulders that cross"))
    t2 = d.get("table2") or []
    if t2:
        names = [k for k in t2[0] if k not in ("quantity", "unit", "statistic", "this_run", "ratio_to_experiments")]
        blocks.append(Table(["quantity", "statistic", "this run"] + names + ["this run / experiments"],
                            [[f"{r['quantity']} [{r['unit']}]", r["statistic"], r["this_run"]]
                             + [r[n] for n in names] + [r["ratio_to_experiments"]] for r in t2],
                            caption="EL1 against the paper's Table 2 (section 4.3)"))
    blocks += _figure(folder, "el1_table2.png", "Paper Figure 11 analogue: H^max and Ec^max at EL1, with the "
                                                "paper's mean +- sd.")
    blocks += _figure(folder, "hazard_maps.png", "Hazard maps: pass frequency, 95th percentiles of the kinetic "
                                                 "energy and of the passing height per cell (paper Figure 12).")
    run = d.get("run_folder", "trajectories")
    blocks.append(Paragraph(f"The run folder {run}/ holds the GeoTIFF rasters (rasters/pass_frequency.tif, "
                            f"energy_p50/p95/p99, height_p50/p95/p99, ...), lines.csv, stops.csv/.geojson, "
                            f"contour.geojson, trajectories.vtu and manifest.json (input hashes, seed, settings)."))
    blocks.append(Link(f"{run}/manifest.json", f"{run}/manifest.json"))
    return Section(STAGE_TITLES["trajectories"], blocks, anchor="trajectories")


def _diagnosis_section(d: dict) -> Section:
    if not d.get("available"):
        return Section(STAGE_TITLES["diagnosis"], [Note(d.get("message", "diagnosis: not available in this version"))],
                       anchor="diagnosis")
    h = d.get("hidden") or {}
    blocks = [Paragraph("Synthetic field recordings (stop points and evaluation-line records) made by the "
                        "scenario with one mechanism switched on, then diagnosed blind: locate the mismatch, "
                        "name the missing physics, model it, show the fit improve."),
              KeyValues([("hidden effect", f"{h.get('mechanism')} = {h.get('value')} in {h.get('location')}"),
                         ("recorded boulders", d.get("n_recorded")),
                         ("boulders per simulation", d.get("n_boulders")),
                         ("bounce law", d.get("scenario_law")),
                         ("verdict", d.get("verdict")),
                         ("mechanism named", f"{d.get('mechanism')} at {d.get('location')}"),
                         ("hidden effect found", d.get("found_hidden_effect")),
                         ("fitted parameter", json.dumps(d.get("parameters"), default=str)),
                         ("located mismatches", d.get("n_mismatch")),
                         ("deviance before / after", f"{fmt((d.get('fit_before') or {}).get('chi2'))} / "
                                                     f"{fmt((d.get('fit_after') or {}).get('chi2'))}"),
                         ("seeds (recordings, diagnosis)", f"{d.get('recordings_seed')}, {d.get('seed')}")])]
    if d.get("report_html"):
        blocks.append(Link(d["report_html"], f"the diagnosis report ({d['report_html']})"))
    return Section(STAGE_TITLES["diagnosis"], blocks, anchor="diagnosis")


def _provenance_section(prov: dict, records: dict, wall_time: float) -> Section:
    seeds = dict(prov.get("seeds", {}))
    for name, rec in records.items():
        if rec.data.get("seed") is not None and name not in seeds:
            seeds[name] = rec.data["seed"]
    kv = KeyValues([("rockpipe", prov.get("rockpipe_version")), ("source commit", prov.get("source_commit")),
                    ("python", prov.get("python")), ("platform", prov.get("platform")),
                    ("cores", prov.get("cpu_count")),
                    ("load average at start (1, 5, 15 min)", ", ".join(f"{v:.2f}" for v in prov.get("load_average_start") or [])),
                    ("wall time of this run", wall_time, "s"), ("command", prov.get("command"))])
    pk = prov.get("packages", {})
    return Section("Timings, seeds and versions", [
        _stage_table(records), kv,
        Table(["seed of", "value"], [[k, str(v)] for k, v in seeds.items()], caption="Seeds (same seeds, same numbers)"),
        Table(["package", "version"], [[k, v] for k, v in pk.items()], caption="Package versions")],
        anchor="provenance")


def build_report(folder: Path, records: dict, provenance: dict, wall_time: float, mode: str) -> tuple:
    """``(HtmlReport, summary lines)`` of the stage records in ``folder``."""
    folder = Path(folder)
    data = {name: rec.data for name, rec in records.items()}
    lines = summary_lines(data)
    sections = []
    if "sample" in data:
        sections.append(_sample_section(data["sample"], folder))
    if "campaign" in data:
        sections.append(_campaign_section(data["campaign"]))
    if "fit" in data:
        sections.append(_fit_section(data["fit"], folder))
    if "trajectories" in data:
        sections.append(_trajectory_section(data["trajectories"], folder))
    if "diagnosis" in data:
        sections.append(_diagnosis_section(data["diagnosis"]))
    sections.append(_provenance_section(provenance, records, wall_time))
    summary = [Paragraph(s) for s in lines]
    law = data.get("trajectories", {}).get("law", {})
    if law.get("substitute"):
        summary.insert(0, Note("The bounce law is a stand-in (see below): read the hazard numbers as a "
                               "demonstration of the pipeline, not as an assessment of the slope.", bad=True))
    report = HtmlReport(f"rockpipe main job ({mode})",
                        subtitle=f"rockpipe {provenance.get('rockpipe_version')}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
                                 "soil -> impacts -> bouncing model -> trajectories -> hazard maps",
                        summary=summary, sections=sections)
    return report, lines


def write_report(folder, *, mode: str, records: dict, provenance: dict, wall_time: float) -> tuple:
    """Write ``report.json`` and ``report.html`` into ``folder``; returns ``(html path, json path, summary lines)``."""
    from ..rundir import write_json_atomic

    folder = Path(folder)
    report, lines = build_report(folder, records, provenance, wall_time, mode)
    payload = {"mode": mode, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "summary": lines,
               "wall_time_s": wall_time, "provenance": provenance, "stage_order": list(records),
               "stages": {name: {**rec.to_dict(), "reused_in_this_run": rec.reused} for name, rec in records.items()}}
    json_path = write_json_atomic(folder / REPORT_JSON, payload, default=_default)
    html_path = report.write(folder / REPORT_HTML)
    return html_path, json_path, lines


def _default(v):
    return v.item() if hasattr(v, "item") else str(v)
