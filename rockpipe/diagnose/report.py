"""The diagnosis report: ``report.json`` and a self-contained ``report.html`` (inline PNGs).

Sections of the HTML: the summary in plain words, the located mismatch
(table), the candidates and the chosen mechanism with its fitted parameter
and 95 % interval, the fit before/after (deviance, PSIS-LOO, energy
distances), CDFs of each component before/after against the recordings,
standardized residuals against the locating covariate, and for the
trajectory level a map of the stop points.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..report.html import Figure, HtmlReport, KeyValues, Note, Paragraph, Section, Table, figure_png
from .core import FDR, LOO_DRAWS, MIN_GOF_P, DiagnosisResult, write_json
from .impact import SIGNATURE

log = logging.getLogger(__name__)


def summary_text(r: DiagnosisResult) -> str:
    """The verdict in plain words."""
    n = len(r.mismatch)
    if r.verdict == "consistent":
        omnibus = r.fit_before.get("omnibus")
        return (f"The recordings are consistent with the {r.level}-level model: none of the "
                f"{r.fit_before.get('n_components', 0)} stratified checks disagrees at a false-discovery rate of "
                f"{100 * FDR:g} %." + (f" {omnibus_text(omnibus)}" if omnibus else "")
                + (f" {detection_text(r.fit_before['detection'])}" if r.fit_before.get("detection") else "")
                + (f" {calibration_text(r.calibration)}" if r.calibration else ""))
    # the strongest check of a measured quantity leads: a directional test's means are projections on a
    # candidate's signature, in no unit a reader can compare with the recordings
    plain = [m for m in r.mismatch if m["quantity"] != SIGNATURE]
    n_dir = sum(m["quantity"] == SIGNATURE for m in r.mismatch)
    checks = (f"{n} of the {r.fit_before.get('n_components', 0)} stratified checks "
              f"{'disagrees' if n == 1 else 'disagree'}")
    if not r.mismatch:
        # sent to the candidates by the omnibus test (core.OMNIBUS_ROUTE_P): no check disagrees alone
        o = r.fit_before.get("omnibus") or {}
        lead = (f"None of the {r.fit_before.get('n_components', 0)} stratified checks disagrees alone, but the "
                f"{o.get('n_components', '?')} checks of recorded quantities disagree together (omnibus p "
                f"{o.get('p', float('nan')):.2g}), so the candidates were modelled.")
    elif plain:
        top = plain[0]
        lead = (checks + f"{f' ({n_dir} of them directional tests along candidate signatures)' if n_dir else ''}; "
                f"the strongest on a recorded quantity is {top['quantity']} ({top['where']}), observed mean "
                f"{top['mean_observed']:.4g} against {top['mean_simulated']:.4g} simulated (standardized difference "
                f"{top['effect_size']:+.2f}, {_q_text(top['evidence']['q'])}).")
    else:
        # only directional tests: their means are projections, so the sentence names the signature instead
        top = r.mismatch[0]
        kind = "a directional test along a candidate's signature" if n == 1 else \
            "all directional tests along candidate signatures"
        lead = (checks + f", {kind}: no recorded quantity disagrees alone, but the means move together "
                f"along the signature of {top['where']} (standardized "
                f"difference {top['effect_size']:+.2f}, {_q_text(top['evidence']['q'])}).")
    if r.verdict == "missing_physics":
        p = r.parameters
        loo = r.fit_after.get("loo", {})
        return (lead + f" The mismatch is explained by {_named(r.mechanism)}: "
                f"{p['name']} = {p['estimate']:.3g}{_unit(p)} (95 % interval {p['low']:.3g} to {p['high']:.3g}; "
                f"absent = {p['baseline']:.3g}). With it, {r.fit_after.get('n_significant', 0)} checks disagree, "
                f"the deviance falls from {r.fit_before['chi2']:.1f} to {r.fit_after['chi2']:.1f}; the PSIS-LOO "
                f"elpd difference (fitted - baseline) is {loo.get('elpd_diff', float('nan')):+.1f} "
                f"(SE {loo.get('dse', float('nan')):.1f})." + look_alike_text(r.mechanism))
    closest = r.fit_after.get("closest_candidate")
    entry = next((c for c in r.candidates if f"{c['mechanism']} @ {c['location']}" == closest), None)
    why = why_not_explained(entry) if entry else f"still leaves {r.fit_after.get('n_significant', '?')} checks " \
        "in disagreement"
    return (lead + " No catalogued mechanism explains it" + (f" (the closest, {closest}, {why})" if closest else "")
            + ": the missing physics is unexplained.")


def look_alike_text(mechanism: dict, subject: str = "it") -> str:
    """A sentence naming the mechanisms that explain the recordings as well (empty when none do).

    ``subject`` is how the sentence refers to the named mechanism ("it" after the verdict's sentence).

    >>> look_alike_text({"name": "contact_damping", "look_alikes": [{"name": "porosity", "location":
    ...     "everywhere", "parameter": "porosity", "units": "-", "estimate": 0.2444, "elpd_diff": -0.7, "dse": 25.1}]})
    ' The recordings do not tell it from porosity (everywhere) with porosity = 0.244 (PSIS-LOO difference -0.7, \
SE 25.1): both explain them, so only a measurement that separates the two can decide.'
    """
    alikes = mechanism.get("look_alikes") or []
    if not alikes:
        return ""
    parts = [_named(a) + (f" with {a['parameter']} = {a['estimate']:.3g}{_unit(a)}" if a.get("estimate") is not None
                          else "") + f" (PSIS-LOO difference {a['elpd_diff']:+.1f}, SE {a['dse']:.1f})" for a in alikes]
    both = "both explain" if len(parts) == 1 else "all explain"
    return (f" The recordings do not tell {subject} from {' or '.join(parts)}: {both} them, so only a measurement that "
            f"separates the {'two' if len(parts) == 1 else 'candidates'} can decide.")


def why_not_explained(entry: dict) -> str:
    """Why a modelled candidate (its entry in ``candidates``) does not explain the recordings, in words.

    >>> why_not_explained({"n_significant_after": 0, "loo": {"elpd_diff": 97.0, "dse": 36.3}, "loo_improves": True,
    ...                    "omnibus_after": {"p": 0.004}, "omnibus_rule": False})
    'leaves no check in disagreement alone, but its checks lean together (omnibus p 0.004)'
    >>> why_not_explained({"n_significant_after": 3, "loo": {"elpd_diff": 2.2, "dse": 43.7}, "loo_improves": False})
    'still leaves 3 checks in disagreement; PSIS-LOO gains only +2.2 (SE 43.7)'
    >>> why_not_explained({"n_significant_after": 0, "loo": {"elpd_diff": -12.7, "dse": 34.2}, "loo_improves": False})
    'it predicts no better than the baseline (PSIS-LOO -12.7, SE 34.2)'
    """
    n = int(entry.get("n_significant_after") or 0)
    reasons = [f"still leaves {n} check{'s' if n != 1 else ''} in disagreement"] if n else []
    if entry.get("omnibus_rule") is False:
        lean = f"its checks lean together (omnibus p {entry['omnibus_after']['p']:.2g})"
        reasons.append(lean if n else "leaves no check in disagreement alone, but " + lean)
    if entry.get("loo_improves") is False:
        loo = entry.get("loo") or {}
        diff, dse = loo.get("elpd_diff", float("nan")), loo.get("dse", float("nan"))
        reasons.append(f"PSIS-LOO gains only {diff:+.1f} (SE {dse:.1f})" if diff > 0 else
                       f"it predicts no better than the baseline (PSIS-LOO {diff:+.1f}, SE {dse:.1f})")
    gof = entry.get("goodness_of_fit")
    if gof and gof.get("p") is not None and gof["p"] < MIN_GOF_P:
        reasons.append(f"recordings simulated from its fit score better than these (goodness of fit p {gof['p']:.2g})")
    if entry.get("edge_estimate"):
        reasons.append("its estimate is at the edge of what can be simulated")
    return "; ".join(reasons) or "leaves too much of the deviance"


def _cdf_figure(level, samples):
    import matplotlib.pyplot as plt
    obs = level.marginals(samples["observed"])
    base = level.marginals(samples["baseline"])
    fitted = level.marginals(samples["fitted"]) if samples.get("fitted") is not None else {}
    names = list(obs)
    if not names:
        return None
    ncol = min(3, len(names))
    nrow = int(np.ceil(len(names) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        for data, lab, style in ((obs[name], "recorded", "k-"), (base.get(name), "baseline", "C0--"),
                                 (fitted.get(name), "fitted", "C3-")):
            if data is None or len(data) == 0:
                continue
            x = np.sort(np.asarray(data, float))
            x = x[np.isfinite(x)]
            ax.plot(x, np.arange(1, len(x) + 1) / len(x), style, label=lab, lw=1.4)
        ax.set_xlabel(name)
        ax.set_ylabel("CDF")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Cumulative distributions: recordings, baseline and fitted model")
    return figure_png(fig, dpi=90)


#: Axis labels of the residual panels whose strata name their covariate (``"alpha_in in [25, 35)"``).
PANEL_LABELS = {"alpha_in": "incidence angle alpha_in [deg]", "v_in": "incident speed v_in [m/s]",
                "omega_in": "incident spin omega_in [rad/s]", "boulder_radius": "boulder radius [m]",
                "zone": "zone (id)"}


def residual_panel(where: str, default: str) -> str | None:
    """The panel of a stratum in the residual figure: its covariate, ``"zone"``, else ``default``.

    One panel per covariate, so strata of different covariates (and units) never share an axis. The
    whole sample (``"all"``) and the per-release strata have no place along a covariate: None (they
    are in the mismatch table).

    >>> residual_panel("alpha_in in [25, 35)", "s"), residual_panel("zone 2", "s"), residual_panel("line L1", "s")
    ('alpha_in', 'zone', 's')
    >>> residual_panel("all", "s") is None and residual_panel("line L1, release 2", "s") is None
    True
    """
    if " in [" in where:
        return where.split(" in [")[0]
    if where.startswith("zone "):
        return "zone"
    if where == "all" or where.startswith("release ") or ", release " in where:
        return None
    return default


def _residual_figure(samples, covariate_label):
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    t0, t1 = samples["table_before"], samples.get("table_after")
    if t0 is None or not len(t0):
        return None
    tables = [(t0, "baseline", "o--", 1.0)] + ([(t1, "fitted", "s-", 0.6)] if t1 is not None else [])
    panel_of = {w: residual_panel(w, covariate_label) for t, *_ in tables for w in t["where"]}
    placed = t0[np.isfinite(t0["position"].to_numpy(float)) & t0["where"].map(panel_of).notna()]
    panels = list(dict.fromkeys(panel_of[w] for w in placed["where"]))
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(2.0 + 3.4 * len(panels), 3.6), sharey=True, squeeze=False)
    qs = list(dict.fromkeys(placed["quantity"]))
    colour = {q: plt.get_cmap("tab20" if len(qs) > 10 else "tab10")(j) for j, q in enumerate(qs)}
    for ax, panel in zip(axes[0], panels):
        for t, _, style, alpha in tables:
            here = t[np.isfinite(t["position"].to_numpy(float)) & (t["where"].map(panel_of) == panel)]
            for q in qs:
                rows = here[here["quantity"] == q].sort_values("position")
                if len(rows):
                    ax.plot(rows["position"], rows["z"], style, color=colour[q], alpha=alpha, ms=4)
        if panel == "zone":
            ax.set_xticks(sorted(set(placed.loc[placed["where"].map(panel_of) == "zone", "position"])))
        ax.axhline(0, color="k", lw=0.8)
        for v in (-3, 3):
            ax.axhline(v, color="grey", lw=0.6, ls=":")
        ax.set_xlabel(PANEL_LABELS.get(panel, panel), fontsize=8)
    axes[0][0].set_ylabel("z = (observed - simulated) / SE")
    # colour: the quantity; line style: the model
    handles = [Line2D([], [], color=colour[q], lw=2, label=q) for q in qs]
    handles += [Line2D([], [], color="0.3", ls=style[1:], marker=style[0], alpha=alpha, label=label)
                for _, label, style, alpha in tables]
    fig.legend(handles=handles, fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle("Standardized residuals of the stratified checks, by covariate (dotted: z = +/- 3)")
    fig.tight_layout()
    return figure_png(fig, dpi=90)


def _map_figure(level, samples, result):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(11, 4.2))
    if level.dem is not None:
        xc, yc = level.dem.spec.centres()
        cs = ax.contour(xc, yc, level.dem.data, levels=15, colors="0.7", linewidths=0.6)
        ax.clabel(cs, fontsize=6, fmt="%.0f")
        if level.zones.raster is not None:
            zr = level.zones.raster
            zx, zy = zr.spec.centres()
            ax.contourf(zx, zy, zr.data, levels=np.arange(np.nanmin(zr.data) - 0.5, np.nanmax(zr.data) + 1),
                        cmap="Pastel1", alpha=0.35)
            gx, gy = np.meshgrid(zx, zy)
            for z in np.unique(zr.data[np.isfinite(zr.data)]):
                here = zr.data == z
                ax.text(gx[here].mean(), gy[here].mean(), f"zone {z:g}", fontsize=8, color="0.35",
                        ha="center", va="center")
    for key, style, lab in (("baseline", dict(c="C0", s=4, alpha=0.3), "baseline stops"),
                            ("fitted", dict(c="C3", s=5, alpha=0.5), "fitted-model stops"),
                            ("observed", dict(c="k", s=14, marker="x", linewidths=0.8), "recorded stops")):
        smp = samples.get(key)
        if smp is not None and len(smp.stops):
            ax.scatter(smp.stops["x"], smp.stops["y"], label=lab, **style)
    for name, pts in zip(level.line_names, level.line_points):
        p = np.asarray(pts)
        ax.plot(p[:, 0], p[:, 1], "m-", lw=1)
        label_at = p[np.argmax(p[:, 1])]           # the upper end, kept inside the terrain below
        if level.dem is not None:
            xc, yc = level.dem.spec.centres()
            label_at = (np.clip(label_at[0], xc[0], xc[-1]), np.clip(label_at[1], yc[0], yc[-1]))
        ax.annotate(name, label_at, xytext=(2, -9), textcoords="offset points", fontsize=8, color="m")
    o = level._origin
    ax.plot(*o, "k^", ms=8, label="release")
    cand = samples.get("candidate")
    if cand is not None and "polygon" in cand.spec:
        poly = np.asarray(cand.spec["polygon"] + (cand.spec["polygon"][0],))
        ax.plot(poly[:, 0], poly[:, 1], "r-", lw=1.5, label=f"{cand.mechanism} area")
    if level.dem is not None:
        xc, yc = level.dem.spec.centres()
        ax.set_xlim(xc[0], xc[-1])
        ax.set_ylim(yc[0], yc[-1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("Stop points: recordings, baseline and fitted model (zones shaded)")
    return figure_png(fig, dpi=90)


def write_report(result: DiagnosisResult, samples: dict, level, out_dir) -> DiagnosisResult:
    """Write ``report.json`` and ``report.html`` into ``out_dir``; sets their paths on ``result``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result.report_json = out / "report.json"
    result.report_html = out / "report.html"
    write_json(result, result.report_json)
    figs = []
    cdf = _cdf_figure(level, samples)
    if cdf:
        figs.append(("CDFs before and after", cdf, "Each recorded quantity: the recordings (black), the baseline "
                     "model (dashed) and the model with the named mechanism fitted (red)."))
    cov = "distance along the slope s [m] (lines: their position)" if level.name == "trajectory" else "stratum"
    res = _residual_figure(samples, cov)
    if res:
        figs.append(("Residuals against the locating covariate", res,
                     "The z of each stratified check at the middle of its stratum, before (baseline) and after "
                     "(fitted); the checks of the whole sample and of single releases are in the mismatch table."))
    if level.name == "trajectory":
        figs.append(("Map", _map_figure(level, samples, result), "Stop points of the recordings and of both "
                     "models over the terrain's contours [m], the zones shaded and numbered, the evaluation lines "
                     "in magenta."))
    mism = [{"quantity": "directional test" if m["quantity"] == SIGNATURE else m["quantity"],
             "where": f"along the signature of {m['where']}" if m["quantity"] == SIGNATURE else m["where"],
             "units": m.get("units") or "-", "standardized difference": m["effect_size"],
             "observed mean": m["mean_observed"], "simulated mean": m["mean_simulated"],
             "q": m["evidence"]["q"] or "< 1e-300"}       # an underflowed q-value is no certainty
            for m in result.mismatch]
    cands = [{"rank": c["rank"] if c["rank"] is not None else "moved from " + c["location_search"]["moved_from"],
              "mechanism": c["mechanism"], "location": c["location"],
              "share explained": c["share_explained"], "AIC - baseline": c["delta_aic_baseline"],
              "parameter": f"{c.get('parameter', '')} [{c.get('units') or '-'}]",
              "estimate": (c.get("estimate") or {}).get("estimate"), "deviance fitted": c.get("chi2_fitted"),
              "checks failing after": c.get("n_significant_after"),
              "elpd_diff (PSIS-LOO)": (c.get("loo") or {}).get("elpd_diff"),
              "goodness of fit p": (c.get("goodness_of_fit") or {}).get("p"),
              "omnibus p after": (c.get("omnibus_after") or {}).get("p"),
              "realisation check p": (c.get("realisation_check") or {}).get("p"), "explains": c.get("explains")}
             for c in result.candidates]
    # a check the level does not make (goodness of fit and realisation checks are the trajectory
    # level's) would be a column of dashes that pushes the verdict column off the page
    for col in ("goodness of fit p", "omnibus p after", "realisation check p"):
        if cands and all(c[col] is None for c in cands):
            for c in cands:
                del c[col]
    fit_rows = []
    closest = result.fit_after.get("closest_candidate")
    after = (f"after (the closest, {closest}, fitted; not named)" if closest and not result.mechanism
             else "after (fitted)")
    for lab, f in (("before (baseline)", result.fit_before), (after, result.fit_after)):
        fit_rows.append({"model": lab, "deviance chi2": f.get("chi2"), "checks failing": f.get("n_significant"),
                         "elpd_loo": f.get("elpd_loo"), "energy distances": f.get("energy_distance")})
    loo = result.fit_after.get("loo")
    p = result.parameters
    mechanism = [Paragraph(f"{_named(result.mechanism)}: "
                           f"{result.mechanism['doc']}") if result.mechanism else Paragraph("none named")]
    if p:
        mechanism.append(Paragraph(
            f"{p['name']} = {p['estimate']:.4g}{_unit(p)} (95 % interval {p['low']:.4g} to {p['high']:.4g}; "
            f"absent = {p['baseline']:.4g}{'; the estimate is at the edge of the grid' if p.get('at_edge') else ''})"))
    if result.mechanism and result.mechanism.get("look_alikes"):
        mechanism.append(Paragraph("Look-alikes." + look_alike_text(result.mechanism, result.mechanism["name"])))
    fit = [Table.from_records(fit_rows, digits=4)]
    if loo:
        fit.append(Paragraph(f"PSIS-LOO: elpd difference (fitted - baseline) {loo['elpd_diff']:.2f}, SE "
                             f"{loo['dse']:.2f}; {_pareto_text(loo)}."))
    sections = [
        Section("Located mismatch", [Table.from_records(mism, digits=4, caption=(
            f"The checks that disagree at a false-discovery rate of {100 * FDR:g} %, strongest first. The "
            "standardized difference is (observed - simulated mean) / simulated sd; a directional test's means "
            "are projections on a candidate's signature."))] if mism else [Paragraph("none")]),
        Section("Mechanism", mechanism),
        Section("Candidates", [Table.from_records(cands, list(cands[0]), digits=4)] if cands else [Paragraph(
            "none modelled" + (": the recordings are consistent" if result.verdict == "consistent" else ""))]),
        Section("Fit before and after", fit),
    ]
    if result.calibration:
        sections.append(Section("Calibration", [Paragraph(calibration_text(result.calibration))]))
    if result.fit_before.get("detection"):
        sections.append(Section("What these recordings can resolve", [
            Paragraph(detection_text(result.fit_before["detection"])),
            Table.from_records(detection_rows(result.fit_before["detection"]), digits=4)]))
    sections += [Section(title, [Figure.from_png(img, caption=caption, alt=title)]) for title, img, caption in figs]
    report = HtmlReport(f"Mismatch diagnosis ({result.level} level)",
                        summary=[Note(f"Verdict: {result.verdict}. {summary_text(result)}",
                                      bad=result.verdict != "consistent")],
                        sections=sections,
                        footer=[Paragraph(f"Root seed {result.seed} (every simulation's seed derives from it: "
                                          "the same seed gives the same report)."),
                                KeyValues(setup_items(result.setup), caption="Set-up")])
    report.write(result.report_html)
    return result


#: Omnibus p-value below which a consistent verdict's summary warns that the checks disagree together.
OMNIBUS_WARN_P = 0.01


def omnibus_text(o: dict) -> str:
    """One sentence on the omnibus test of the per-quantity checks (``fit_before["omnibus"]``).

    >>> omnibus_text({"statistic": 75.7, "df": 9.1, "scale": 3.5, "p": 0.0031, "n_components": 32})
    'Together, though, the 32 checks of recorded quantities disagree (sum of squared z 75.7, about 9.1 independent checks; omnibus p 0.0031): the model misses something too small to locate in any one of them.'
    >>> omnibus_text({"statistic": 20.2, "df": 8.8, "scale": 3.6, "p": 0.87, "n_components": 32})
    'Together they agree too (omnibus p 0.87 over the 32 checks of recorded quantities).'
    """
    if o["p"] < OMNIBUS_WARN_P:
        return (f"Together, though, the {o['n_components']} checks of recorded quantities disagree (sum of squared "
                f"z {o['statistic']:.1f}, about {o['df']:.1f} independent checks; omnibus p {o['p']:.2g}): the model "
                "misses something too small to locate in any one of them.")
    return (f"Together they agree too (omnibus p {o['p']:.2g} over the {o['n_components']} checks of recorded "
            "quantities).")


def detection_text(d: dict) -> str:
    """One sentence on the detection limits (``fit_before["detection"]``, from the candidates' probes).

    >>> detection_text({"porosity": {"parameter": "porosity", "units": "-", "baseline": 0.165, "limit": None,
    ...                              "probes": [{"value": 0.2195, "expected_z": 0.0},
    ...                                         {"value": 0.2686, "expected_z": 3.1}], "z_needed": 4.5},
    ...                 "soil_depth": {"parameter": "depth", "units": "m", "baseline": 3.75, "limit": 1.8,
    ...                                "probes": [], "z_needed": 4.5}})
    'With 80 % power these recordings would reveal soil_depth below 1.8 m; no change of porosity as far as 0.2686 would be.'
    """
    seen, unseen = [], []
    for name, e in d.items():
        if e.get("limit") is None:
            far = max((p["value"] for p in e.get("probes", [])), key=lambda v: abs(v - e["baseline"]), default=None)
            unseen.append(name + (f" as far as {far:.4g}" if far is not None else ""))
        else:
            unit = "" if e.get("units") in (None, "", "-") else f" {e['units']}"
            side = "below" if e["limit"] < e["baseline"] else "above"
            seen.append(f"{name} {side} {e['limit']:.3g}{unit}")
    out = []
    if seen:
        out.append("With 80 % power these recordings would reveal " + ", ".join(seen))
    if unseen:
        out.append(("no change of " if seen else "With 80 % power these recordings would reveal no change of ")
                   + ", ".join(unseen) + " would be" * bool(seen))
    return "; ".join(out) + "."


def detection_rows(d: dict) -> list[dict]:
    """Rows of the detection-limit table of the HTML report.

    A limit measured again on independent bed sets (``bed_sets``) says so, and one they did not confirm
    gives the level's own.

    >>> e = {"parameter": "porosity", "baseline": 0.165, "limit": None, "z_needed": 4.5,
    ...      "probes": [{"value": 0.2686, "expected_z": 2.6, "by_bed_set": [3.7, 2.5, 1.7]}],
    ...      "level_beds": {"limit": 0.2624, "probes": []}, "bed_sets": {"sets": 3}}
    >>> row = detection_rows({"porosity": e})[0]
    >>> row["detectable beyond"]
    "not within the probes (0.2624 on the level's own beds, not confirmed on 3 independent bed sets)"
    >>> row["expected z at the probes"]
    '0.2686: 2.6 (bed sets 3.7, 2.5, 1.7)'
    """
    rows = []
    for name, e in d.items():
        beyond = "not within the probes" if e["limit"] is None else e["limit"]
        own, sets = (e.get("level_beds") or {}).get("limit"), (e.get("bed_sets") or {}).get("sets")
        if sets and own is not None:
            shown = beyond if e["limit"] is None else f"{e['limit']:.4g}"
            beyond = (f"{shown} ({own:.4g} on the level's own beds, "
                      + ("not confirmed on" if e["limit"] is None else "measured again on")
                      + f" {sets} independent bed sets)")
        zs = ", ".join(f"{p['value']:.4g}{' (check)' if p.get('checked') else ''}: {p['expected_z']:.1f}"
                       + (" (bed sets " + ", ".join(f"{z:.1f}" for z in p["by_bed_set"]) + ")"
                          if p.get("by_bed_set") else "") for p in e["probes"])
        rows.append({"mechanism": name, "parameter": e["parameter"], "absent": e["baseline"],
                     "detectable beyond": beyond, "expected z at the probes": zs, "z needed": e["z_needed"]})
    return rows


def calibration_text(c: dict) -> str:
    """One sentence on a calibration (``DiagnosisResult.calibration``).

    >>> calibration_text({"name": "porosity", "units": "-", "estimate": 0.2212, "low": 0.165, "high": 0.2736,
    ...     "baseline": 0.165, "mechanism": "porosity", "location": "everywhere", "at_edge": False,
    ...     "chi2_fitted": 40.0, "loo": {"elpd_diff": 1.5, "dse": 3.0}, "explains": False})
    'Calibrated porosity = 0.221 (95 % interval 0.165 to 0.274; described 0.165); PSIS-LOO elpd difference (fitted - described) +1.5 (SE 3.0): the recordings do not tell the fitted value from the described one.'
    """
    loo = c.get("loo") or {}
    diff, dse = loo.get("elpd_diff", float("nan")), loo.get("dse", float("nan"))
    inside = c["low"] <= c["baseline"] <= c["high"]
    verdict = ("the recordings do not tell the fitted value from the described one" if inside
               else "the described value lies outside the interval")
    edge = "; at the edge of the grid" if c.get("at_edge") else ""
    return (f"Calibrated {c['name']} = {c['estimate']:.3g}{_unit(c)} (95 % interval {c['low']:.3g} to "
            f"{c['high']:.3g}; described {c['baseline']:.3g}){edge}; "
            f"PSIS-LOO elpd difference (fitted - described) {diff:+.1f} (SE {dse:.1f}): {verdict}.")


def _pareto_text(loo: dict) -> str:
    """The Pareto-k diagnostic of a PSIS-LOO comparison, or why there is none.

    The pointwise log-likelihoods have :data:`rockpipe.diagnose.core.LOO_DRAWS` draws (bootstrap
    weightings of the simulation); arviz cannot fit the Pareto tail of so few (its k is infinite,
    null in ``report.json``), which says nothing about the comparison.
    """
    ks = [loo.get("pareto_k_max_baseline"), loo.get("pareto_k_max_fitted")]
    if all(k is not None and np.isfinite(k) for k in ks):
        return f"max Pareto k {ks[0]:.2f} (baseline) / {ks[1]:.2f} (fitted)"
    return (f"Pareto k not estimable from the {LOO_DRAWS} draws of the predictive (too few for its tail fit; "
            "not a diagnostic here, docs/diagnose.md)")


def setup_items(setup: dict, prefix: str = "") -> list:
    """``[(key, value)]`` rows of a nested set-up description, nested keys joined by dots.

    >>> setup_items({"n": 3, "lines": ["L60", "L120"], "soil": {"porosity": 0.2}, "bed_seed": 12000})
    [('n', 3), ('lines', 'L60, L120'), ('soil.porosity', 0.2), ('bed_seed', '12000')]
    """
    rows = []
    for key, value in setup.items():
        if isinstance(value, dict) and value:
            rows += setup_items(value, f"{prefix}{key}.")
        elif isinstance(value, (list, tuple)):
            rows.append((f"{prefix}{key}", ", ".join(str(v) for v in value) if value else "-"))
        elif "seed" in key and isinstance(value, int):
            rows.append((f"{prefix}{key}", str(value)))      # an identifier: no thousands separators
        else:
            rows.append((f"{prefix}{key}", "-" if value == {} else value))
    return rows


def _unit(parameters: dict) -> str:
    """`` <units>`` of a fitted parameter, empty for a dimensionless one (``-``: "0.35 -" reads as a minus)."""
    u = parameters.get("units") or ""
    return "" if u in ("-", "") else f" {u}"


def _named(mechanism: dict) -> str:
    """``name at location``, or ``name (everywhere)`` for a mechanism that acts everywhere."""
    loc = mechanism.get("location")
    return f"{mechanism['name']} (everywhere)" if loc in (None, "everywhere") else f"{mechanism['name']} at {loc}"


def _q_text(q: float) -> str:
    """``q = 3.2e-05``, or ``q < 1e-300`` where the q-value underflowed to 0 (a "q = 0" claims certainty)."""
    return "q < 1e-300" if q == 0 else f"q = {q:.2g}"
