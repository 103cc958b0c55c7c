"""Shared fixtures: the engine, and small samples generated once per session."""

from __future__ import annotations

import pytest

from rockpipe.errors import EngineNotFoundError


@pytest.fixture(scope="session")
def engine():
    """The default engine, or a skip that says why there is none."""
    from rockpipe.engine import find_engine

    try:
        return find_engine()
    except EngineNotFoundError as exc:
        pytest.skip(f"no LAMMPS engine: {exc}")


@pytest.fixture(scope="session")
def disc_sample(engine, tmp_path_factory):
    """A narrow disc sample (30 R_m wide), generation friction 0."""
    from rockpipe.dem.sample import generate_sample
    from rockpipe.dem.settings import SampleSettings

    folder = tmp_path_factory.mktemp("disc_sample")
    return generate_sample(SampleSettings(width_ratio=30.0, seed=7), folder, engine=engine, n_points=20)


@pytest.fixture(scope="session")
def clump_sample(engine, tmp_path_factory):
    """A narrow clump sample (20 R_m wide)."""
    from rockpipe.dem.sample import generate_sample
    from rockpipe.dem.settings import SampleSettings

    folder = tmp_path_factory.mktemp("clump_sample")
    return generate_sample(SampleSettings(grain_shape="clump", width_ratio=20.0, seed=3), folder,
                           engine=engine, n_points=10)
