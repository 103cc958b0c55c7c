import sys
from pathlib import Path

import pytest

from rockpipe.engine import ENV_VAR, find_engine, run_and_check
from rockpipe.engine.external import ExternalEngine, describe_returncode
from rockpipe.engine.locate import search_order
from rockpipe.errors import EngineError, EngineNotFoundError
from rockpipe.rundir import RunFolder

GOOD_DECK = """units si
dimension 2
boundary f f p
atom_style sphere
region box block 0 1 0 1 -0.5 0.5
create_box 1 box
print "ROCKPIPE answer 42"
print "ROCKPIPE_END_OF_RUN"
"""

WHEEL_LMP = Path(sys.prefix) / "bin" / "lmp"


def test_env_var_naming_a_missing_executable_says_how_to_fix(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "/nonexistent/lmp")
    with pytest.raises(EngineNotFoundError, match="not found"):
        find_engine()


def test_explicit_argument_wins_over_env_var(monkeypatch, engine):
    monkeypatch.setenv(ENV_VAR, "/nonexistent/lmp")
    assert find_engine("python").name == "lammps-python"


def _fail(message):
    def factory():
        raise EngineNotFoundError(message)
    return factory


def test_search_order_argument_then_variable_then_fallbacks(monkeypatch):
    made = []

    def make(spec):
        made.append(spec)
        return f"engine:{spec}"

    fallbacks = (("first", _fail("no first")), ("second", lambda: "engine:second"), ("third", lambda: "never"))
    kw = dict(env_var="ROCKPIPE_TEST_ENGINE", make=make, fallbacks=fallbacks, program="X", how_to_fix="Fix it.")
    monkeypatch.delenv("ROCKPIPE_TEST_ENGINE", raising=False)
    assert search_order(None, **kw) == "engine:second"            # a failing fallback passes to the next
    monkeypatch.setenv("ROCKPIPE_TEST_ENGINE", "from-env")
    assert search_order(None, **kw) == "engine:from-env"          # the variable beats the fallbacks
    assert search_order("given", **kw) == "engine:given"          # the argument beats the variable
    assert made == ["from-env", "given"]

    def broken(spec):
        raise EngineNotFoundError(f"{spec} is broken")
    with pytest.raises(EngineNotFoundError, match="given is broken"):   # an explicit choice is never skipped
        search_order("given", **{**kw, "make": broken})


def test_no_lammps_anywhere_lists_what_was_tried(monkeypatch, tmp_path):
    import rockpipe.engine.inprocess as inprocess

    class NoBinding:
        def __init__(self):
            raise EngineNotFoundError("the lammps module cannot be imported")

    monkeypatch.setattr(inprocess, "InProcessEngine", NoBinding)
    monkeypatch.delenv(ENV_VAR, raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(EngineNotFoundError) as err:
        find_engine()
    msg = str(err.value)
    assert msg.startswith("no LAMMPS engine found (ROCKPIPE_LMP is not set; in-process binding: the lammps module "
                          "cannot be imported; lmp on the PATH: 'lmp' is not on the PATH). Install")
    # then lmp on the PATH is the last place looked at
    lmp = tmp_path / "lmp"
    lmp.write_text("#!/bin/sh\n")
    lmp.chmod(0o755)
    found = find_engine()
    assert isinstance(found, ExternalEngine) and found.executable == lmp.resolve()


def test_external_engine_finds_its_executable_like_every_engine(monkeypatch, tmp_path):
    with pytest.raises(EngineNotFoundError) as err:
        ExternalEngine(tmp_path / "no-lmp")
    assert str(err.value) == (f"LAMMPS executable {str(tmp_path / 'no-lmp')!r} not found or not executable. "
                              "Give the full path of an lmp binary built with the GRANULAR and RIGID packages.")
    lmp = tmp_path / "my-lmp"
    lmp.write_text("#!/bin/sh\n")
    with pytest.raises(EngineNotFoundError, match="not found or not executable"):   # present but not executable
        ExternalEngine(lmp)
    lmp.chmod(0o755)
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.chdir(tmp_path.parent)
    assert ExternalEngine("my-lmp").executable == lmp.resolve()    # a name on the PATH, made absolute
    assert ExternalEngine(lmp).executable.is_absolute()


def test_returncode_in_words():
    assert describe_returncode(-9) == "terminated by signal 9 (SIGKILL)"
    assert describe_returncode(2) == "exited with code 2"


@pytest.fixture(params=["python", "external"])
def any_engine(request, engine):
    if request.param == "python":
        return find_engine("python")
    if not WHEEL_LMP.exists():
        pytest.skip(f"no lmp executable at {WHEEL_LMP}")
    return ExternalEngine(WHEEL_LMP)


def test_a_good_deck_runs_and_passes_the_checks(any_engine, tmp_path):
    run = RunFolder.create(tmp_path / "ok")
    run.write_deck(GOOD_DECK)
    report = run_and_check(any_engine, run)
    assert report.finished and not report.errors
    assert "22 Jul 2025" in report.version


def test_an_engine_error_carries_message_command_and_folder(any_engine, tmp_path):
    run = RunFolder.create(tmp_path / "bad")
    run.write_deck(GOOD_DECK.replace("create_box 1 box", "create_box 1 box\nfix 1 all nve/bogus"))
    with pytest.raises(EngineError) as err:
        run_and_check(any_engine, run)
    text = str(err.value)
    assert "nve/bogus" in text
    assert str(run.path) in text and err.value.command
    assert err.value.folder == run.path


def test_a_deck_without_end_marker_is_rejected(any_engine, tmp_path):
    run = RunFolder.create(tmp_path / "short")
    run.write_deck(GOOD_DECK.replace('print "ROCKPIPE_END_OF_RUN"\n', ""))
    with pytest.raises(EngineError, match="end-of-run marker"):
        run_and_check(any_engine, run)


def test_external_engine_given_a_relative_path(monkeypatch, tmp_path, engine):
    if not WHEEL_LMP.exists():
        pytest.skip(f"no lmp executable at {WHEEL_LMP}")
    monkeypatch.chdir(WHEEL_LMP.parent)
    external = find_engine("./lmp")
    run = RunFolder.create(tmp_path / "rel")  # the run's cwd is elsewhere
    run.write_deck(GOOD_DECK)
    assert run_and_check(external, run).finished


def test_external_engine_reports_its_version(engine):
    if not WHEEL_LMP.exists():
        pytest.skip(f"no lmp executable at {WHEEL_LMP}")
    assert "22 Jul 2025" in ExternalEngine(WHEEL_LMP).version


def test_in_process_and_external_engines_agree(disc_sample, tmp_path, engine):
    """Same deck, two ways to run it: the same numbers."""
    if not WHEEL_LMP.exists():
        pytest.skip(f"no lmp executable at {WHEEL_LMP}")
    from rockpipe.dem.impact import run_impact
    from rockpipe.dem.settings import ImpactSettings

    settings = ImpactSettings(speed=20.0, angle_deg=60.0, spin=-6.0, point=10, radius_ratio=2.0)
    a = run_impact(disc_sample, settings, tmp_path / "a", engine=find_engine("python"))
    b = run_impact(disc_sample, settings, tmp_path / "b", engine=ExternalEngine(WHEEL_LMP))
    assert a.v_re == b.v_re
