"""Write and read LAMMPS data files of ``atom_style sphere`` beds.

rockpipe writes the initial grain layout itself and reads back the files
LAMMPS' ``write_data`` produces. ``read_data`` turns the density column
into a mass with the 3D formula m = 4/3 pi r^3 rho even in 2D, and
``write_data`` inverts the same formula, so masses survive the round trip
exactly; rockpipe therefore writes that "3D-equivalent" density.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import SampleError

ATOM_COLUMNS = ["id", "type", "diameter", "density", "x", "y", "z"]


def density_for_mass(mass, radius):
    """The ``read_data`` density column that gives ``mass`` [kg/m^3]."""
    return np.asarray(mass, dtype=float) / (4.0 / 3.0 * math.pi * np.asarray(radius, dtype=float) ** 3)


def write_bed(path: str | Path, atoms: pd.DataFrame, box: tuple[float, float, float, float],
              n_types: int = 2, title: str = "rockpipe bed", *, velocities: bool = False) -> Path:
    """Write ``atoms`` (columns id, mol, x, y, radius, mass) as a data file.

    ``box`` is (xlo, xhi, ylo, yhi) [m]; z spans [-0.5, 0.5] (unit thickness).
    An optional ``type`` column gives the atom types (1 otherwise: soil;
    type 3 marks frozen bedrock grains). With ``velocities`` the columns vx,
    vy [m/s] and omegaz [rad/s] are written as a Velocities section, so that
    a bed read with :func:`read_bed` is written back unchanged.
    """
    path = Path(path)
    xlo, xhi, ylo, yhi = box
    dens = density_for_mass(atoms["mass"], atoms["radius"])
    types = atoms["type"] if "type" in atoms.columns else pd.Series(1, index=atoms.index)
    lines = [title, "", f"{len(atoms)} atoms", f"{n_types} atom types", "",
             f"{float(xlo)!r} {float(xhi)!r} xlo xhi", f"{float(ylo)!r} {float(yhi)!r} ylo yhi", "-0.5 0.5 zlo zhi", "",
             "Atoms # sphere", ""]
    for i, t, d, rho, x, y in zip(atoms["id"], types, 2.0 * atoms["radius"], dens, atoms["x"], atoms["y"]):
        lines.append(f"{int(i)} {int(t)} {float(d)!r} {float(rho)!r} {float(x)!r} {float(y)!r} 0.0")
    if velocities:
        lines += ["", "Velocities", ""]
        lines += [f"{int(i)} {float(vx)!r} {float(vy)!r} 0.0 0.0 0.0 {float(w)!r}"
                  for i, vx, vy, w in zip(atoms["id"], atoms["vx"], atoms["vy"], atoms["omegaz"])]
    lines += ["", "Molecules", ""]
    lines += [f"{int(i)} {int(m)}" for i, m in zip(atoms["id"], atoms["mol"])]
    path.write_text("\n".join(lines) + "\n")
    return path


def _sections(text: str) -> dict[str, list[str]]:
    """Split a data file into {section header: data lines}; header lines under ''."""
    sections: dict[str, list[str]] = {"": []}
    current = ""
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip() if not raw.strip().startswith("Atoms") else raw.strip()
        if not line:
            continue
        head = line.split("#")[0].strip()
        if head in ("Atoms", "Velocities", "Molecules", "Masses", "Ellipsoids"):
            current = head
            sections[current] = []
        else:
            sections[current].append(line)
    return sections


def read_bed(path: str | Path) -> tuple[pd.DataFrame, tuple[float, float, float, float]]:
    """Read a ``write_data`` file of a sphere bed.

    Returns
    -------
    atoms : DataFrame
        Columns id, type, mol, x, y, radius [m], mass [kg], vx, vy [m/s],
        omegaz [rad/s], sorted by id.
    box : tuple
        (xlo, xhi, ylo, yhi) [m].
    """
    path = Path(path)
    if not path.is_file():
        raise SampleError(f"bed data file {path} is missing")
    try:
        sections = _sections(path.read_text())
        box = {}
        for line in sections[""]:
            parts = line.split()
            if len(parts) == 4 and parts[2].endswith("lo") and parts[3].endswith("hi"):
                box[parts[2][0]] = (float(parts[0]), float(parts[1]))
        rows = [line.split() for line in sections["Atoms"]]
        atoms = pd.DataFrame([r[:7] for r in rows], columns=ATOM_COLUMNS).astype(
            {"id": "int64", "type": "int64", "diameter": float, "density": float,
             "x": float, "y": float, "z": float})
    except (KeyError, ValueError, IndexError) as exc:
        raise SampleError(f"bed data file {path} is corrupt: {exc}") from None
    if atoms.empty:
        raise SampleError(f"bed data file {path} has no atoms")
    atoms["radius"] = atoms["diameter"] / 2.0
    atoms["mass"] = 4.0 / 3.0 * math.pi * atoms["radius"] ** 3 * atoms["density"]
    mol = {int(a): int(b) for a, b in (l.split()[:2] for l in sections.get("Molecules", []))}
    atoms["mol"] = atoms["id"].map(mol).fillna(atoms["id"]).astype("int64")
    vel = {int(p[0]): (float(p[1]), float(p[2]), float(p[6])) for p in
           (l.split() for l in sections.get("Velocities", []))}
    v = np.array([vel.get(int(i), (0.0, 0.0, 0.0)) for i in atoms["id"]])
    atoms["vx"], atoms["vy"], atoms["omegaz"] = v[:, 0], v[:, 1], v[:, 2]
    atoms = atoms.drop(columns=["diameter", "density", "z"]).sort_values("id").reset_index(drop=True)
    return atoms, (*box["x"], *box["y"])


def write_rigid_bodies(path: str | Path, atoms: pd.DataFrame, density: float) -> Path:
    """Write the ``infile`` of ``fix rigid/small`` for the clumps of ``atoms``.

    Each molecule's mass and centre come from its discs as LAMMPS sums
    them; its inertia is that of the slab shaped as the union of its discs
    (:func:`rockpipe.dem.geometry.plate_inertia`), scaled to that mass.
    Velocities and angular momentum are those of the bodies' current
    motion (zero for a new layout), so a settled bed stays as it was.
    """
    from .geometry import plate_inertia

    lines = ["# rockpipe: rigid clumps (fix rigid/small infile), SI units",
             "# id mass xcm ycm zcm ixx iyy izz ixy ixz iyz vxcm vycm vzcm lx ly lz ixcm iycm izcm",
             str(atoms["mol"].nunique())]
    has_velocity = {"vx", "vy", "omegaz"} <= set(atoms.columns)
    for mol, discs in atoms.groupby("mol", sort=True):
        mass = float(discs["mass"].sum())
        xcm = float((discs["mass"] * discs["x"]).sum() / mass)
        ycm = float((discs["mass"] * discs["y"]).sum() / mass)
        plate_mass, _, inertia = plate_inertia(discs["x"], discs["y"], discs["radius"], density)
        inertia = [i * mass / plate_mass for i in inertia]  # exact mass, raster shape
        vx = vy = lz = 0.0
        if has_velocity:
            vx = float((discs["mass"] * discs["vx"]).sum() / mass)
            vy = float((discs["mass"] * discs["vy"]).sum() / mass)
            lz = inertia[2] * float(discs["omegaz"].mean())  # all discs of a body share omega
        values = [mass, xcm, ycm, 0.0, *inertia, vx, vy, 0.0, 0.0, 0.0, lz]
        lines.append(f"{int(mol)} " + " ".join(repr(float(v)) for v in values) + " 0 0 0")
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path
