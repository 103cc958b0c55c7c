"""Tests of rockpipe.parsing on synthetic text and on real LAMMPS 22Jul2025 output.

The fixtures in tests/data were written by LAMMPS 22 Jul 2025 - Update 4:
log_ok (two runs, result lines, end marker), log_error (unknown fix style),
log_lost_atoms (thermo_modify lost error), log_lost_atoms_warn (lost warn,
warning inside the thermo block), dump_triclinic (columns in a shuffled
order, an i_ property), dump_empty_group (frames with 0 atoms).
"""

from __future__ import annotations

import doctest
import gzip
import io
import itertools
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rockpipe import parsing
from rockpipe.errors import EngineError, ParseError
from rockpipe.parsing import (
    END_MARKER,
    DumpFrame,
    check_log,
    iter_dump_frames,
    read_dump,
    read_key_values,
    read_thermo,
    scan_log,
)

DATA = Path(__file__).parent / "data"

ATOMS = {
    "id": [5, 1, 9],
    "type": [2, 1, 1],
    "mol": [1, 1, 2],
    "x": [0.5, 1.25, -3.0],
    "y": [1e-3, 2.0, 3.5],
    "c_pe": [-6.77, -6.5, -1.0],
    "i_flag": [0, 7, 0],
}


def frame_text(timestep: int, atoms: dict[str, list], order: list[str] | None = None,
               bounds: str = "pp pp pp",
               box_lines: tuple[str, ...] = ("0 10", "-1 1", "0 5")) -> str:
    """One dump custom frame with the columns written in ``order``."""
    order = list(atoms) if order is None else order
    natoms = len(next(iter(atoms.values()))) if atoms else 0
    lines = ["ITEM: TIMESTEP", str(timestep), "ITEM: NUMBER OF ATOMS", str(natoms),
             f"ITEM: BOX BOUNDS {bounds}", *box_lines, "ITEM: ATOMS " + " ".join(order)]
    for i in range(natoms):
        lines.append(" ".join(str(atoms[name][i]) for name in order))
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- dumps

@pytest.mark.parametrize("order", [list(ATOMS), list(reversed(ATOMS)),
                                   ["x", "i_flag", "id", "c_pe", "type", "y", "mol"]])
def test_dump_columns_are_named_by_header_not_position(order):
    [frame] = iter_dump_frames(frame_text(3, ATOMS, order))
    assert list(frame.atoms.columns) == order
    for name, values in ATOMS.items():
        np.testing.assert_array_equal(frame.atoms[name].to_numpy(), values, err_msg=name)


def test_dump_dtypes_by_column_name():
    [frame] = iter_dump_frames(frame_text(0, ATOMS))
    dtypes = frame.atoms.dtypes
    for name in ("id", "type", "mol", "i_flag"):
        assert dtypes[name] == np.int64, name
    for name in ("x", "y", "c_pe"):
        assert dtypes[name] == np.float64, name


def test_dump_frame_metadata():
    [frame] = iter_dump_frames(frame_text(1200, ATOMS))
    assert isinstance(frame, DumpFrame)
    assert (frame.timestep, frame.natoms) == (1200, 3)
    assert frame.box == ((0.0, 10.0), (-1.0, 1.0), (0.0, 5.0))
    with pytest.raises(AttributeError):
        frame.timestep = 5  # frozen


def test_real_triclinic_dump_two_frames():
    frames = list(iter_dump_frames(DATA / "dump_triclinic.lammpstrj"))
    assert [f.timestep for f in frames] == [0, 5]
    # "xy xz yz" bounds lines have a third number (the tilt), dropped
    assert frames[0].box == ((0.0, 2.5), (0.0, 2.0), (0.0, 1.0))
    atoms = frames[1].atoms
    assert list(atoms.columns) == ["type", "vx", "i_flag", "x", "id", "y", "z"]
    assert atoms["i_flag"].dtype == np.int64 and atoms["id"].dtype == np.int64
    row = atoms.set_index("id").loc[3]
    assert row["i_flag"] == 7
    assert row["vx"] == pytest.approx(-0.710351)
    assert row["y"] == pytest.approx(0.998703)


def test_read_dump_long_format():
    table = read_dump(DATA / "dump_triclinic.lammpstrj")
    assert list(table.columns) == ["timestep", "type", "vx", "i_flag", "x", "id", "y", "z"]
    assert table["timestep"].dtype == np.int64
    assert table["timestep"].tolist() == [0] * 4 + [5] * 4
    assert table.loc[table.timestep == 5, "x"].iloc[3] == pytest.approx(2.01276)


def test_empty_frames_real_dump():
    frames = list(iter_dump_frames(DATA / "dump_empty_group.lammpstrj"))
    assert [(f.timestep, f.natoms, len(f.atoms)) for f in frames] == [(0, 0, 0), (5, 0, 0)]
    assert list(frames[0].atoms.columns) == ["id", "type", "x", "y", "z"]
    assert frames[0].atoms["id"].dtype == np.int64
    table = read_dump(DATA / "dump_empty_group.lammpstrj")
    assert len(table) == 0
    assert list(table.columns) == ["timestep", "id", "type", "x", "y", "z"]


def test_empty_frame_between_full_frames_keeps_dtypes():
    empty = {name: [] for name in ATOMS}
    text = frame_text(0, ATOMS) + frame_text(10, empty) + frame_text(20, ATOMS)
    frames = list(iter_dump_frames(text))
    assert [f.natoms for f in frames] == [3, 0, 3]
    table = read_dump(text)
    assert table["timestep"].tolist() == [0, 0, 0, 20, 20, 20]
    assert table["id"].dtype == np.int64 and table["x"].dtype == np.float64


def test_source_forms_agree(tmp_path):
    text = frame_text(0, ATOMS) + frame_text(1, ATOMS)
    plain = tmp_path / "dump.atoms"
    plain.write_text(text)
    gz = tmp_path / "dump.atoms.gz"
    with gzip.open(gz, "wt") as handle:
        handle.write(text)
    reference = read_dump(text)
    for source in (plain, str(plain), gz, io.StringIO(text)):
        pd.testing.assert_frame_equal(read_dump(source), reference)


def test_unit_and_time_items_are_skipped():
    text = "ITEM: UNITS\nlj\nITEM: TIME\n0.005\n" + frame_text(1, ATOMS)
    [frame] = iter_dump_frames(text)
    assert frame.timestep == 1 and frame.natoms == 3


def _cut_points(text: str) -> dict[str, int]:
    """Offsets where a killed run could have stopped writing the 2nd frame."""
    second = text.index("ITEM: TIMESTEP", 1)
    last_row = text.rstrip("\n").rindex("\n") + 1
    return {
        "after TIMESTEP item": second + len("ITEM: TIMESTEP\n"),
        "inside box bounds": text.index("ITEM: BOX", second) + len("ITEM: BOX BOUNDS pp pp pp\n0 10\n"),
        "missing atom rows": last_row,
        "half an atom row": last_row + 6,
    }


@pytest.mark.parametrize("where", ["after TIMESTEP item", "inside box bounds",
                                   "missing atom rows", "half an atom row"])
def test_truncated_dump(tmp_path, where):
    text = frame_text(0, ATOMS) + frame_text(50, ATOMS)
    path = tmp_path / "killed.dump"
    path.write_text(text[:_cut_points(text)[where]])
    with pytest.raises(ParseError) as info:
        list(iter_dump_frames(path))
    message = str(info.value)
    assert str(path) in message and "line" in message and "truncated" in message
    with pytest.raises(ParseError):
        read_dump(path)
    frames = list(iter_dump_frames(path, allow_truncated=True))
    assert [f.timestep for f in frames] == [0]
    assert read_dump(path, allow_truncated=True)["timestep"].tolist() == [0, 0, 0]


def test_truncated_real_dump_mid_row(tmp_path):
    text = (DATA / "dump_triclinic.lammpstrj").read_text()
    path = tmp_path / "dump.tri"
    path.write_text(text[:-20])  # stops in the middle of the last atom row
    with pytest.raises(ParseError, match=r"dump\.tri line 26: file ends inside the frame starting at line 14"):
        read_dump(path)
    assert read_dump(path, allow_truncated=True)["timestep"].unique().tolist() == [0]


def test_malformed_row_inside_file_raises_even_if_truncation_allowed(tmp_path):
    text = frame_text(0, ATOMS) + frame_text(1, ATOMS)
    lines = text.splitlines()
    lines[10] = "1 2 3"  # second atom row of frame 0: too few values
    path = tmp_path / "bad.dump"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ParseError, match=r"bad\.dump line 11: expected 7 values"):
        list(iter_dump_frames(path, allow_truncated=True))


def test_non_numeric_value_names_line_and_column(tmp_path):
    text = frame_text(0, ATOMS).replace("1.25", "abc") + frame_text(1, ATOMS)
    path = tmp_path / "nan.dump"
    path.write_text(text)
    with pytest.raises(ParseError, match=r"nan\.dump line 11: column 'x'"):
        read_dump(path)


def test_garbage_instead_of_item_line():
    with pytest.raises(ParseError, match="expected an 'ITEM:' line"):
        list(iter_dump_frames("this is not a dump\nat all\n"))


@pytest.mark.parametrize("content", ["", "\n\n  \n"])
def test_empty_dump_raises(tmp_path, content):
    path = tmp_path / "empty.dump"
    path.write_text(content)
    assert list(iter_dump_frames(path)) == []
    with pytest.raises(ParseError, match=r"dump .*empty\.dump is empty"):
        read_dump(path)


# ---------------------------------------------------------------- thermo

def test_thermo_two_runs_real_log():
    runs = read_thermo(DATA / "log_ok.lammps")
    assert len(runs) == 2
    first, second = runs
    assert list(first.columns) == ["Step", "Temp", "E_pair", "E_mol", "TotEng", "Press"]
    assert list(second.columns) == ["Step", "Temp", "PotEng", "KinEng", "TotEng", "Press"]
    assert first["Step"].tolist() == [0, 10, 20, 30]
    assert second["Step"].tolist() == [30, 40, 50]
    assert first["Step"].dtype == np.int64
    assert (first.drop(columns="Step").dtypes == np.float64).all()
    assert first["E_mol"].dtype == np.float64  # printed as "0" but not a counter
    assert second["Temp"].iloc[-1] == pytest.approx(1.4908893)
    assert first["Press"].iloc[0] == pytest.approx(-3.7261673)


def test_thermo_skips_warning_inside_block_real_log():
    [run] = read_thermo(DATA / "log_lost_atoms_warn.lammps")
    assert run["Step"].tolist() == [0, 10, 20, 30, 40, 50]
    assert run["TotEng"].iloc[1] == pytest.approx(70.111153)


def test_thermo_synthetic_warnings_and_two_runs():
    log = "\n".join([
        "LAMMPS (22 Jul 2025 - Update 4)",
        "Per MPI rank memory allocation (min/avg/max) = 2.7 | 2.7 | 2.7 Mbytes",
        "WARNING: Communication cutoff is shorter than a bond length (src/comm.cpp:1)",
        "   Step          Temp          c_pe[1]",
        "         0   1.5           -4.0",
        "WARNING: Lost atoms: original 10 current 9",
        "For more information see https://docs.lammps.org/err0008 (src/thermo.cpp:532)",
        "       100   1.25          -nan",
        "Loop time of 0.1 on 1 procs for 100 steps with 9 atoms",
        "Step 3 is not a thermo header: it comes outside a block",
        "Per MPI rank memory allocation (min/avg/max) = 2.7 | 2.7 | 2.7 Mbytes",
        "Step Volume",
        "100 8.0",
        "WARNING: something",
        "200 9.5",
        "Loop time of 0.1 on 1 procs for 100 steps with 9 atoms",
    ])
    first, second = read_thermo(log)
    assert list(first.columns) == ["Step", "Temp", "c_pe[1]"]
    assert first["Step"].tolist() == [0, 100]
    assert np.isnan(first["c_pe[1]"].iloc[1])
    assert second.to_dict("list") == {"Step": [100, 200], "Volume": [8.0, 9.5]}


def test_thermo_block_cut_by_error_is_kept():
    [run] = read_thermo(DATA / "log_lost_atoms.lammps")
    assert run["Step"].tolist() == [0]
    assert read_thermo(DATA / "log_error.lammps") == []


# ---------------------------------------------------------------- logs

def test_scan_log_ok():
    report = scan_log((DATA / "log_ok.lammps").read_text())
    assert report.version == "22 Jul 2025 - Update 4"
    assert report.errors == [] and report.warnings == []
    assert report.finished and not report.lost_atoms
    tail = report.last_lines.splitlines()
    assert len(tail) == 20 and tail[-1].startswith("Total wall time")


def test_scan_log_error():
    report = scan_log((DATA / "log_error.lammps").read_text())
    assert report.errors == ["ERROR: Unrecognized fix style 'nvt/bogus' (src/src/modify.cpp:929)"]
    assert not report.finished and not report.lost_atoms


def test_scan_log_lost_atoms_error_and_warning():
    error = scan_log((DATA / "log_lost_atoms.lammps").read_text())
    assert error.lost_atoms and error.errors[0].startswith("ERROR: Lost atoms: original 32")
    warned = scan_log((DATA / "log_lost_atoms_warn.lammps").read_text())
    assert warned.lost_atoms and warned.finished and warned.errors == []
    assert warned.warnings == ["WARNING: Lost atoms: original 32 current 23"]


def test_scan_log_proc_error_and_echoed_marker():
    text = "\n".join(["LAMMPS (22 Jul 2025 - Update 4)",
                      f'print "{END_MARKER}"',  # echo only: LAMMPS died before printing
                      "ERROR on proc 3: Out of range atoms - cannot compute PPPM (src/kspace.cpp:1)"])
    report = scan_log(text)
    assert report.errors == ["ERROR on proc 3: Out of range atoms - cannot compute PPPM (src/kspace.cpp:1)"]
    assert not report.finished
    assert scan_log("no banner\n").version is None


def test_check_log_ok_returns_report():
    report = check_log(DATA / "log_ok.lammps", command="lmp -in in.deck", folder=DATA)
    assert report.finished and report.version == "22 Jul 2025 - Update 4"


def test_check_log_error_line(tmp_path):
    log = tmp_path / "log.lammps"
    log.write_text((DATA / "log_error.lammps").read_text())
    with pytest.raises(EngineError) as info:
        check_log(log, command="lmp -in in.deck", folder=tmp_path)
    error = info.value
    line = "ERROR: Unrecognized fix style 'nvt/bogus' (src/src/modify.cpp:929)"
    assert line in str(error) and str(tmp_path) in str(error)
    assert error.command == "lmp -in in.deck"
    assert "Last input line: fix 1 all nvt/bogus" in error.log_tail


def test_check_log_lost_atoms_error(tmp_path):
    with pytest.raises(EngineError) as info:
        check_log(DATA / "log_lost_atoms.lammps", folder=tmp_path)
    assert "ERROR: Lost atoms: original 32 current 23" in str(info.value)
    assert str(tmp_path) in str(info.value)


def test_check_log_lost_atoms_warning_fails_finished_run(tmp_path):
    with pytest.raises(EngineError) as info:
        check_log(DATA / "log_lost_atoms_warn.lammps", folder=tmp_path)
    assert "WARNING: Lost atoms: original 32 current 23" in str(info.value)
    assert "lost" in info.value.message and str(tmp_path) in str(info.value)


def test_check_log_missing_marker(tmp_path):
    text = (DATA / "log_ok.lammps").read_text()
    log = tmp_path / "log.lammps"
    log.write_text(text[:text.index('print "ROCKPIPE_END_OF_RUN"')])  # killed before the end
    with pytest.raises(EngineError) as info:
        check_log(log, command="mpirun lmp", folder=tmp_path)
    assert "LAMMPS stopped before the end-of-run marker" in str(info.value)
    assert str(tmp_path) in str(info.value) and info.value.log_tail
    assert info.value.log_tail.splitlines()[-1].startswith("ROCKPIPE status")


def test_check_log_missing_file(tmp_path):
    with pytest.raises(EngineError, match="not found") as info:
        check_log(tmp_path / "log.lammps", command="lmp", folder=tmp_path)
    assert str(tmp_path) in str(info.value)


# ---------------------------------------------------------------- result lines

def test_read_key_values_real_log():
    values = read_key_values(DATA / "log_ok.lammps")
    # the echoed 'print "ROCKPIPE natoms $(atoms)"' lines must not leak in
    assert values == {"natoms": 108, "porosity": 0.2031, "status": "converged"}
    assert type(values["natoms"]) is int and type(values["porosity"]) is float


def test_read_key_values_last_wins_and_prefix():
    text = "\n".join(["ROCKPIPE porosity 0.2", "ROCKPIPE porosity 0.25", "ROCKPIPE lonely",
                      "OTHER porosity 9", "ROCKPIPE label two words", "ROCKPIPE e 1e-3", ""])
    assert read_key_values(text) == {"porosity": 0.25, "label": "two words", "e": 0.001}
    assert read_key_values(text, prefix="OTHER") == {"porosity": 9}
    assert read_key_values(io.StringIO("ROCKPIPE n 3\n")) == {"n": 3}


def test_docstring_examples_run():
    result = doctest.testmod(parsing, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 6 and result.failed == 0


def test_fast_path_for_uniform_dumps_matches_the_careful_reader(tmp_path):
    """A file of equal frames takes the stride-sliced path; text the line reader."""
    frames = []
    for step in range(0, 50, 5):
        frames += ["ITEM: TIMESTEP", str(step), "ITEM: NUMBER OF ATOMS", "2",
                   "ITEM: BOX BOUNDS ff ff pp", "0 9", "0 20", "-0.5 0.5",
                   "ITEM: ATOMS id x vy c_n_contacts",
                   f"7 {step * 0.1} {-1.0 + step} {step % 3}", f"9 {step * 0.2} 2.5e-3 0"]
    text = "\n".join(frames) + "\n"
    path = tmp_path / "uniform.dump"
    path.write_text(text)
    fast = parsing._read_uniform_dump(path)
    assert fast is not None, "the uniform file should take the fast path"
    pd.testing.assert_frame_equal(read_dump(path), read_dump(text))
    assert list(read_dump(path).columns) == ["timestep", "id", "x", "vy", "c_n_contacts"]
    # an irregular file (truncated) falls back to the careful reader and its error
    path.write_text(text[:-10])
    assert parsing._read_uniform_dump(path) is None
    with pytest.raises(ParseError, match="truncated"):
        read_dump(path)
