"""Validation on real field recordings (``../shared/data``): Authume, Chant Sura, Tschamut.

* :mod:`.loaders` -- readers of each data set's files (units, frames, clear errors).
* :mod:`.metrics` -- CDFs, energy distance, interval coverage, log score.
* :mod:`.sim` -- point releases with recorded sizes, pooled runs.
* :mod:`.authume`, :mod:`.chant_sura`, :mod:`.tschamut` -- the three validations.
* :mod:`.report` -- ``report.html`` (inline PNGs) and ``metrics.json``.
* :mod:`.cli` -- ``rockpipe validate authume|chant_sura|tschamut|all``.

See docs/validation.md.
"""
