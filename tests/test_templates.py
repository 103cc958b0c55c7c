import pytest

from rockpipe.errors import TemplateError
from rockpipe.templates import TEMPLATE_DIR, placeholders, render, render_text, template_path


def test_render_fills_and_keeps_lammps_variables():
    text = "variable a equal ${b}+$(v_c)+$x\nrun {{steps}}\n"
    assert render_text(text, {"steps": 10}) == "variable a equal ${b}+$(v_c)+$x\nrun 10\n"


def test_missing_key_is_an_error():
    with pytest.raises(TemplateError, match="no value for placeholder.*steps"):
        render_text("run {{steps}} {{dt}}", {"dt": 1.0})


def test_unknown_key_is_an_error():
    with pytest.raises(TemplateError, match="unknown placeholder.*stpes"):
        render_text("run {{steps}}", {"steps": 1, "stpes": 2})


def test_malformed_placeholder_survives_and_is_caught():
    with pytest.raises(TemplateError, match="malformed"):
        render_text("run {{ 3steps }}", {})


def test_floats_render_exactly():
    assert render_text("{{x}}", {"x": 0.1 + 0.2}) == repr(0.1 + 0.2)


def test_unknown_template_lists_the_available_ones():
    with pytest.raises(TemplateError, match="settle.lmp"):
        template_path("nope.lmp")


# Campaign fragments are fed piecewise to a live LAMMPS instance; the
# worker checks each step itself, so they carry no end-of-run marker.
FRAGMENTS = {"campaign_setup.lmp.template", "campaign_impact.lmp.template", "campaign_reset.lmp.template"}
DECKS = sorted(p for p in TEMPLATE_DIR.glob("*.template") if p.name not in FRAGMENTS)


def test_fragments_are_named_and_exist():
    assert FRAGMENTS <= {p.name for p in TEMPLATE_DIR.glob("*.template")}


@pytest.mark.parametrize("path", DECKS, ids=lambda p: p.name)
def test_every_deck_prints_the_end_marker_last(path):
    text = path.read_text()
    commands = [l for l in text.splitlines() if l.strip() and not l.strip().startswith("#")]
    assert commands[-1].split() == ["print", '"ROCKPIPE_END_OF_RUN"']
    assert placeholders(text), "a template without placeholders belongs in code review"
    with pytest.raises(TemplateError):
        render(path.name.removesuffix(".template"), {})
