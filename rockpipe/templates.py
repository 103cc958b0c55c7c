"""Render LAMMPS deck templates from ``lmp_inputs/``.

LAMMPS itself uses ``$x``, ``${name}`` and ``$(expr)``, so templates mark
rockpipe's placeholders as ``{{name}}``, which LAMMPS never uses. Rendering
is strict: a placeholder without a value, a value without a placeholder and
any ``{{`` or ``}}`` left after substitution are errors. No deck is built by
string concatenation anywhere else in rockpipe.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Mapping

import numpy as np

from .errors import TemplateError

#: Folder holding the deck templates, shipped beside the package.
TEMPLATE_DIR = Path(__file__).resolve().parent.parent / "lmp_inputs"

_PLACEHOLDER = re.compile(r"\{\{\s*([A-Za-z_][A-Za-z0-9_]*)\s*\}\}")


def template_path(name: str) -> Path:
    """Path of the template ``name`` (e.g. ``"impact.lmp"``)."""
    path = TEMPLATE_DIR / f"{name}.template"
    if not path.is_file():
        available = sorted(p.name.removesuffix(".template") for p in TEMPLATE_DIR.glob("*.template"))
        raise TemplateError(f"no deck template {name!r} in {TEMPLATE_DIR}; available: {available}")
    return path


def placeholders(text: str) -> set[str]:
    """Names of the ``{{name}}`` placeholders in a template text.

    Examples
    --------
    >>> sorted(placeholders("timestep {{dt}}\\nrun {{steps}} # ${x} stays"))
    ['dt', 'steps']
    """
    return set(_PLACEHOLDER.findall(text))


def _format(value: object) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (float, np.floating)):
        return repr(float(value))  # shortest round-trip form: decks are exact
    return str(value)


def render_text(text: str, values: Mapping[str, object], *, source: str = "<template>") -> str:
    """Fill ``{{name}}`` placeholders of ``text`` from ``values``.

    Raises
    ------
    TemplateError
        On a missing or an unknown key, or a placeholder that survives.

    Examples
    --------
    >>> render_text("timestep {{dt}}  # ${keep}", {"dt": 2e-05})
    'timestep 2e-05  # ${keep}'
    """
    wanted = placeholders(text)
    missing = sorted(wanted - set(values))
    unknown = sorted(set(values) - wanted)
    if missing:
        raise TemplateError(f"{source}: no value for placeholder(s) {missing}")
    if unknown:
        raise TemplateError(f"{source}: value(s) given for unknown placeholder(s) {unknown}")
    rendered = _PLACEHOLDER.sub(lambda m: _format(values[m.group(1)]), text)
    if "{{" in rendered or "}}" in rendered:
        raise TemplateError(f"{source}: a malformed placeholder survived rendering")
    return rendered


def render(name: str, values: Mapping[str, object]) -> str:
    """Render the template ``lmp_inputs/<name>.template`` with ``values``."""
    path = template_path(name)
    return render_text(path.read_text(), values, source=path.name)


def deck_hash(text: str) -> str:
    """SHA-256 of a rendered deck, recorded in result metadata."""
    return hashlib.sha256(text.encode()).hexdigest()
