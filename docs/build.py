"""Build rockpipe's documentation from scratch: ``python docs/build.py [--quick] [--check] [--out DIR]``.

``./run.sh docs [--quick] [--check]`` calls this script. Every build is a
clean one: the gallery's examples run again (their simulations in
``OUT/gallery-work[-quick]``) and regenerate every figure. Sphinx runs with
``-W --keep-going``: any warning fails the build, after all of them have been
reported.

* ``--quick``: the same examples on smaller runs (``ROCKPIPE_DOCS_QUICK=1``),
  for CI.
* ``--check``: build a second time, from scratch, into ``OUT/check`` and
  compare the SHA-256 of every image of the two builds; exit 1 if any
  differs (the figures must depend on the commit only), 2 if some differ
  but the sources (package, Stan programs, decks, scenarios, examples)
  changed meanwhile (inconclusive).

Output: ``OUT/html`` (default ``OUT = docs/_build``) and
``OUT/figure-hashes.json`` (image -> SHA-256, and the build's wall time).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
#: What the figures are made from: the package (code, Stan programs, decks, shipped data), the
#: scenarios and the examples. A --check is void if one of them changes between the two builds.
SOURCES = ("rockpipe", "stan", "lmp_inputs", "scenarios", "examples")
GALLERY_OUT = DOCS / "auto_examples"      # sphinx-gallery writes its pages into the source tree
HASH_FILE = "figure-hashes.json"


def image_hashes(html: Path) -> dict[str, str]:
    """SHA-256 of every file of the build's ``_images`` folder, by name."""
    images = html / "_images"
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(images.iterdir()) if p.is_file()} if images.is_dir() else {}


def source_digest() -> dict[str, str]:
    """SHA-256 of every file the figures are made from (:data:`SOURCES`), by path."""
    files = (p for top in SOURCES for p in sorted((ROOT / top).rglob("*"))
             if p.is_file() and "__pycache__" not in p.parts)
    return {str(p.relative_to(ROOT)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def build(out: Path, quick: bool) -> tuple[int, float, dict[str, str]]:
    """One clean build into ``out``; returns (return code, wall time [s], image hashes)."""
    work = out / ("gallery-work-quick" if quick else "gallery-work")
    for folder in (GALLERY_OUT, work, out / "html", out / "doctrees"):
        shutil.rmtree(folder, ignore_errors=True)
    env = {**os.environ, "ROCKPIPE_DOCS_QUICK": "1" if quick else "0", "ROCKPIPE_DOCS_WORK": str(work)}
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-d", str(out / "doctrees"),
           str(DOCS), str(out / "html")]
    print(f"docs: {' '.join(cmd)}  ({'quick' if quick else 'full'} sizes, simulations in {work})", flush=True)
    start = time.perf_counter()
    code = subprocess.call(cmd, env=env)
    wall = time.perf_counter() - start
    hashes = image_hashes(out / "html")
    out.mkdir(parents=True, exist_ok=True)
    (out / HASH_FILE).write_text(json.dumps({"quick": quick, "wall_time_s": round(wall, 1), "images": hashes},
                                            indent=1, sort_keys=True))
    return code, wall, hashes


def compare(first: dict[str, str], second: dict[str, str]) -> list[str]:
    """Names of the images that differ, or exist in one build only."""
    return sorted(n for n in set(first) | set(second) if first.get(n) != second.get(n))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="docs/build.py", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller runs in the examples (CI)")
    parser.add_argument("--check", action="store_true", help="build twice and compare the figures' hashes")
    parser.add_argument("--out", type=Path, default=DOCS / "_build", help="output folder (default docs/_build)")
    args = parser.parse_args(argv)
    out = args.out.resolve()
    sources = source_digest()
    code, wall, hashes = build(out, args.quick)
    print(f"docs: {'built' if code == 0 else 'FAILED'} in {wall:.0f} s, {len(hashes)} images, "
          f"{out / 'html' / 'index.html'}", flush=True)
    if not args.check or not hashes:
        return code
    # the figures do not depend on the warnings: compare them even if the first build warned
    code2, wall2, hashes2 = build(out / "check", args.quick)
    differ = compare(hashes, hashes2)
    print(f"docs: second build {'built' if code2 == 0 else 'FAILED'} in {wall2:.0f} s; "
          f"{len(set(hashes) | set(hashes2)) - len(differ)} of {len(set(hashes) | set(hashes2))} images identical",
          flush=True)
    for name in differ:
        print(f"docs: DIFFERS between the two builds: {name}", flush=True)
    changed = compare(sources, source_digest())
    if changed:
        listed = f"{', '.join(changed[:10])}{' ...' if len(changed) > 10 else ''}"
        print(f"docs: note: {len(changed)} source file(s) changed between the builds: {listed}", flush=True)
        if differ:   # the tree was edited meanwhile: a difference proves nothing
            print("docs: the check is INCONCLUSIVE: run it again on an unchanged tree", flush=True)
            return 2
    return code or code2 or (1 if differ else 0)


if __name__ == "__main__":
    sys.exit(main())
