"""The documentation build: its helpers (fast) and two full quick builds with the same figures (slow).

The fast tests need no engine: the figure functions run on a synthetic
sample folder; the Sphinx helpers (``docs/_ext/rockpipe_docs.py``) need the
docs extra and skip without it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rockpipe import figures
from rockpipe.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def docs_ext():
    pytest.importorskip("sphinx", reason="the docs extra is not installed (pip install -e .[docs])")
    pytest.importorskip("sphinx_gallery", reason="the docs extra is not installed (pip install -e .[docs])")
    return _load(DOCS / "_ext" / "rockpipe_docs.py", "rockpipe_docs_under_test")


# -- figures: a synthetic sample folder --------------------------------------------------
def _discs(rng, n, width, top):
    return pd.DataFrame({"id": np.arange(1, n + 1), "mol": np.arange(1, n + 1),
                         "x": rng.uniform(0.5, width - 0.5, n), "y": rng.uniform(0.3, top, n),
                         "radius": rng.uniform(0.144, 0.456, n)}).assign(
        mass=lambda t: 2650 * np.pi * t["radius"] ** 2)


@pytest.fixture(scope="module")
def fake_sample(tmp_path_factory):
    """A sample folder with the three generation stages, made of random discs (no engine)."""
    from rockpipe.dem.datafile import write_bed
    from rockpipe.dem.sample import Sample
    from rockpipe.dem.settings import SampleSettings

    folder = tmp_path_factory.mktemp("fake_sample")
    settings = SampleSettings(width_ratio=10.0, seed=5)
    rng = np.random.default_rng(5)
    box = (0.0, settings.width, 0.0, 12.0)
    (folder / "deposit").mkdir()
    write_bed(folder / "deposit" / "input.data", _discs(rng, 40, settings.width, 11.0), box)
    write_bed(folder / "deposit" / "deposit.data", _discs(rng, 40, settings.width, 4.5), box)
    bed = _discs(rng, 30, settings.width, 3.6)
    write_bed(folder / "bed.data", bed, box)
    sample = Sample(folder=folder, settings=settings, porosity=0.17, n_grains=30, n_discs=30, mass_ratio=9.0,
                    depth=3.75, timestep=2e-5, impact_points=np.array([1.0, 2.0]), metadata={"seed": 5})
    (folder / "sample.json").write_text(json.dumps(sample.to_dict()))
    return folder, bed


def test_mass_passing_is_the_cumulative_mass_share():
    r, passing = figures.mass_passing([0.3, 0.1, 0.2], [3.0, 1.0, 1.0])
    assert r.tolist() == [0.1, 0.2, 0.3]
    assert passing == pytest.approx([0.2, 0.4, 1.0])
    with pytest.raises(InputError, match="radii"):
        figures.mass_passing([0.1, 0.2], [1.0])


def test_equivalent_radius_of_a_clump_is_that_of_its_area():
    rho = 2650.0
    atoms = pd.DataFrame({"mol": [1, 1, 2], "mass": rho * np.pi * np.array([0.3 ** 2, 0.4 ** 2, 0.2 ** 2])})
    radii = figures.equivalent_radii(atoms, rho)
    assert radii.loc[1] == pytest.approx(0.5) and radii.loc[2] == pytest.approx(0.2)
    with pytest.raises(InputError, match="density"):
        figures.equivalent_radii(atoms, 0.0)


def test_sample_figures_draw_every_grain_and_stage(fake_sample):
    folder, bed = fake_sample
    fig1 = figures.figure1_bed(folder)
    assert len(fig1.axes[0].collections[0].get_paths()) == len(bed)
    fig2 = figures.figure2_generation(folder)
    assert [ax.get_title() for ax in fig2.axes[:3]] == ["random start (40 grains)", "deposit (40 grains)",
                                                        "settled sample (30 grains)"]
    fig5 = figures.grading_curve([folder], labels=["fake"])
    assert fig5.axes[0].get_legend().get_texts()[0].get_text() == "fake (30 grains)"
    with pytest.raises(InputError, match="folders"):
        figures.grading_curve([])


def test_saved_figures_have_no_version_stamp_and_repeat_bytes(fake_sample, tmp_path):
    folder, _ = fake_sample
    a = figures.save_figure(figures.figure2_generation(folder), tmp_path / "a.png")
    b = figures.save_figure(figures.figure2_generation(folder), tmp_path / "b.png")
    assert a.read_bytes() == b.read_bytes()
    assert b"Matplotlib" not in a.read_bytes()


# -- Sphinx helpers -------------------------------------------------------------------------
def test_cli_reference_has_a_section_per_subcommand(docs_ext):
    from rockpipe.cli import build_parser

    text = "\n".join(docs_ext.argparse_rst(build_parser()))
    for command in ("rockpipe dem sample", "rockpipe dem campaign", "rockpipe trajectory run", "rockpipe fit",
                    "rockpipe calibrate", "rockpipe demo"):
        assert f"``{command}``" in text, command
    assert "--width-ratio" in text and "--scheduler" in text
    # the help text does not depend on the terminal
    assert max(len(line) for line in text.splitlines() if line.startswith("    ")) <= docs_ext.HELP_WIDTH + 4


def test_api_reference_lists_public_modules_only(docs_ext):
    names = docs_ext.public_modules("rockpipe", exclude=("rockpipe.campaign.__main__",))
    assert {"rockpipe", "rockpipe.figures", "rockpipe.dem.sample", "rockpipe.trajectory.engine"} <= set(names)
    assert not any(part.startswith("_") for n in names for part in n.split("."))
    assert "rockpipe.dem.sample" not in docs_ext.public_modules("rockpipe", exclude=("rockpipe.dem",))


def test_png_scraper_shows_each_new_file_once(docs_ext, tmp_path, monkeypatch):
    work, gallery = tmp_path / "work", tmp_path / "gallery"
    work.mkdir(), gallery.mkdir()
    monkeypatch.setenv(docs_ext.WORK_ENV, str(work))
    (work / "old.png").write_bytes(b"old")
    scraper = docs_ext.PngFileScraper()
    scraper.start()
    (work / "sub").mkdir()
    (work / "sub" / "figure6.png").write_bytes(b"\x89PNG new")

    def block_vars():
        return {"image_path_iterator": iter(gallery / f"img_{i}.png" for i in range(10))}

    rst = scraper(None, block_vars(), {"src_dir": str(tmp_path)})
    assert "img_0.png" in rst and (gallery / "img_0.png").read_bytes() == b"\x89PNG new"
    assert not (gallery / "img_1.png").exists()            # the file of an earlier build is not shown
    assert scraper(None, block_vars(), {"src_dir": str(tmp_path)}) == ""


def test_figure_hash_comparison_names_every_difference():
    build = _load(DOCS / "build.py", "rockpipe_docs_build_under_test")
    assert build.compare({"a": "1", "b": "2"}, {"a": "1", "b": "2"}) == []
    assert build.compare({"a": "1", "b": "2"}, {"a": "1", "b": "3", "c": "4"}) == ["b", "c"]
    sources = build.source_digest()      # what a --check watches for edits between its two builds
    assert "examples/gallery/plot_01_soil_sample.py" in sources and "rockpipe/figures.py" in sources
    assert not any("__pycache__" in name for name in sources)


# -- the whole build, twice -----------------------------------------------------------------
@pytest.mark.slow
def test_two_quick_builds_give_the_same_figures(engine, tmp_path):
    """``docs/build.py --quick --check``: two clean builds, every figure byte-identical (~10 min on 2 cores)."""
    pytest.importorskip("sphinx", reason="the docs extra is not installed (pip install -e .[docs])")
    out = tmp_path / "docs"
    proc = subprocess.run([sys.executable, str(DOCS / "build.py"), "--quick", "--check", "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    first = json.loads((out / "figure-hashes.json").read_text())["images"]
    second = json.loads((out / "check" / "figure-hashes.json").read_text())["images"]
    assert first == second
    # every example drew its figures: 1-2 (+ grading), 6, 7-9, 11-12 (+ energy map)
    for example, n in (("plot_01_soil_sample", 3), ("plot_02_calibration", 1), ("plot_03_bouncing_model", 3),
                       ("plot_04_trajectories", 3)):
        assert sum(name.startswith(f"sphx_glr_{example}_0") for name in first) >= n, (example, sorted(first))
    for name in first:
        digest = hashlib.sha256((out / "html" / "_images" / name).read_bytes()).hexdigest()
        assert digest == first[name]
