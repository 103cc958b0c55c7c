"""Regenerate the tiny validation fixtures (same formats as ../shared/data, made-up values).

Run: ``python tests/data/validation/make_fixtures.py`` (writes beside this file).
None of these numbers are recordings: they only exercise the readers and the validations.
"""

from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def authume(root: Path) -> None:
    """A 50 m x 20 m slope in the Authume file frame (y vertical), three zones along x."""
    stl = root / "Geometries" / "STL"
    stl.mkdir(parents=True, exist_ok=True)
    xs = np.arange(0.0, 55.0, 5.0)
    zs = np.arange(-10.0, 15.0, 5.0)

    def height(x):                                    # 35 deg down to x = 30 m, then nearly flat
        return np.where(x <= 30, 40.0 - 0.7 * x, 40.0 - 21.0 - 0.05 * (x - 30))

    for colour, (x_lo, x_hi) in {"Blue": (0, 10), "Gray": (10, 30), "Red": (30, 50)}.items():
        lines = ["solid Mesh"]
        for x0 in xs[(xs >= x_lo) & (xs < x_hi)]:
            for z0 in zs[:-1]:
                a, b, c, d = [(x, height(x), z) for x, z in ((x0, z0), (x0 + 5, z0), (x0 + 5, z0 + 5), (x0, z0 + 5))]
                for tri in ((a, b, c), (a, c, d)):
                    lines += ["facet normal 0 1 0", "outer loop"]
                    lines += [f"vertex {p[0]:g} {float(p[1]):g} {p[2]:g}" for p in tri]
                    lines += ["endloop", "endfacet"]
        lines.append("endsolid Mesh")
        (stl / f"DTM_{colour}_zone.stl").write_text("\n".join(lines) + "\n")
    ep = root / "EXP_endpoints"
    ep.mkdir(exist_ok=True)
    rows = [(33.0, 19.4, 1.0, 1246.7, 1.0, 0.85, 0.5), (36.5, 19.3, -2.0, 1004.1, 1.1, 0.8, 0.65),
            (41.0, 19.1, 0.5, 688.1, 0.75, 0.45, 0.4), (28.0, 21.5, 3.0, 650.4, 0.75, 0.65, 0.6),
            (45.0, 18.9, -4.0, 615.7, 1.0, 0.8, 0.7)]
    (ep / "Endpoints_P1.txt").write_text("".join(" ".join(f"{v:g}" for v in r) + "\n" for r in rows))
    dc = root / "Drop_conditions"
    dc.mkdir(exist_ok=True)
    (dc / "positions_P1.xyz").write_text("2.0 43.0 1.0\n2.0 43.0 -1.0\n")
    (dc / "orientations.txt").write_text("q0\tq1\tq2\tq3\n1\t0\t0\t0\n0.9238795325\t0\t-0.3826834324\t0\n")
    hdr = "profile,shape,drop_position,orientation,x_stop,y_stop,z_stop,speed_end,speed_max,t_end\n"
    rk = [("P1", "SP1A", 1, 1, 20.0, 26.3, 0.5), ("P1", "SP3A", 1, 2, 25.0, 22.8, -1.0),
          ("P1", "SP3A", 2, 1, 31.0, 19.2, 1.5), ("P1", "SP2A", 2, 2, 38.0, 18.9, 0.0),
          ("P2", "SP1A", 1, 1, 10.0, 33.3, 0.0)]
    (root / "rockable_simulated_endpoints.csv").write_text(
        hdr + "".join(f"{p},{s},{d},{o},{x},{y},{z},0.001,9.5,19.0\n" for p, s, d, o, x, y, z in rk))


def chant_sura(root: Path) -> None:
    """A 1 m x 1 m crop of a 30 deg plane dipping to -y (EPSG:2056-like coordinates), three events."""
    root.mkdir(parents=True, exist_ok=True)
    x0, y0, cs, n = 2793260.0, 1180270.0, 0.05, 20
    yc = y0 + (np.arange(n) + 0.5) * cs
    z = 2380.0 + np.tan(np.radians(30)) * (yc - y0)            # rows south to north
    grid = np.repeat(z[:, None], n, axis=1)[::-1]              # ESRI ASCII lists rows north to south
    head = f"ncols {n}\nnrows {n}\nxllcorner {x0}\nyllcorner {y0}\ncellsize {cs}\nNODATA_value -32767\n"
    (root / "terrain_rf16_contact_extended.asc").write_text(
        head + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in grid) + "\n")
    cols = ("event_id,trajectory_id,x_m,y_m,z_m,incoming_vx_mps,incoming_vy_mps,incoming_vz_mps,"
            "outgoing_vx_mps,outgoing_vy_mps,outgoing_vz_mps,mass_kg,radius_m\n")
    # (event, incoming segment, x, y, v_in, v_out, mass, radius); T1_impact_01 moves away from the plane
    ev = [("T1_impact_00", "T1_seg00", 0.5, 0.5, (0.0, -4.0, -5.0), (1.0, -2.5, 1.5), 210, 0.2658),
          ("T1_impact_01", "T1_seg01", 0.4, 0.6, (0.5, -6.0, -2.0), (0.3, -3.0, 0.5), 210, 0.2658),
          ("T2_impact_00", "T2_seg00", 0.6, 0.4, (0.2, -3.0, -4.0), (0.1, -2.0, 1.0), 780, 0.4116)]
    (root / "observed_contact_events_extended.csv").write_text(cols + "".join(
        f"{e},{t},{x0 + x},{y0 + y},2380.5,{a[0]},{a[1]},{a[2]},{b[0]},{b[1]},{b[2]},{m},{r}\n"
        for e, t, x, y, a, b, m, r in ev))
    tcols = ("trajectory_id,time_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,omega_x_radps,omega_y_radps,omega_z_radps\n")
    tr = [("T1_seg00", 0.0, 3.0, 0.0), ("T1_seg00", 0.1, 3.0, 0.1), ("T1_seg01", 0.0, -2.0, 0.0),
          ("T2_seg00", 0.0, float("nan"), 0.0)]
    (root / "observed_trajectories_contact_extended.csv").write_text(tcols + "".join(
        f"{t},{s},{x0 + 0.5},{y0 + 0.5},2381,0,-4,-5,{o},{w},0\n" for t, s, o, w in tr))


def tschamut(root: Path) -> None:
    """A 100 m x 150 m proxy terrain at 10 m (slope to -y, flattening) and three releases."""
    root.mkdir(parents=True, exist_ok=True)
    x0, y0, cs, nc, nr = 0.0, 0.0, 10.0, 10, 15
    yc = y0 + (np.arange(nr) + 0.5) * cs
    z = np.where(yc > 50, 0.6 * (yc - 50) + 5.0, 0.1 * yc)
    grid = np.repeat(z[:, None], nc, axis=1)[::-1]
    head = f"ncols {nc}\nnrows {nr}\nxllcorner {x0}\nyllcorner {y0}\ncellsize {cs}\nNODATA_value -9999\n"
    (root / "terrain.asc").write_text(head + "\n".join(" ".join(f"{v:.3f}" for v in row) for row in grid) + "\n")
    rel = [("v001", 50.0, 130.0, 4, 40.0, 0.16, 0.0, -2.0, 0.0), ("v002", 40.0, 125.0, 1, 69.0, 0.1767, 0.5, -1.0, 0.0),
           ("v003", 60.0, 128.0, 2, 79.0, 0.1983, 0.0, -3.0, 0.5)]
    dep = [(50.0, 40.0), (38.0, 55.0), (62.0, 30.0)]

    def ground(y):
        return float(np.interp(y, yc, z))

    rows = ["trajectory_id,experiment_id,x_m,y_m,z_m,ground_z_m,vx_mps,vy_mps,vz_mps,block_id,mass_kg,radius_m,source"]
    for t, x, y, b, m, r, vx, vy, vz in rel:
        g = ground(y)
        rows.append(f"{t},fixture,{x},{y},{g + r},{g},{vx},{vy},{vz},{b},{m},{r},fixture")
    (root / "calibration_release_points.csv").write_text("\n".join(rows) + "\n")
    rows = ["trajectory_id,experiment_id,x_m,y_m,z_m,ground_z_m,release_x_m,release_y_m,release_z_m,"
            "observed_runout_m,block_id,mass_kg,radius_m,source"]
    for (t, x, y, b, m, r, *_), (dx, dy) in zip(rel, dep):
        g = ground(dy)
        rows.append(f"{t},fixture,{dx},{dy},{g + r},{g},{x},{y},{ground(y) + r},{np.hypot(dx - x, dy - y):.6f},"
                    f"{b},{m},{r},fixture")
    (root / "calibration_observed_deposition.csv").write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    authume(HERE / "authume")
    chant_sura(HERE / "chant_sura_2020")
    tschamut(HERE / "tschamut_2014")
