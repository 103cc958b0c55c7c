"""Stan backends: PyStan 3 (httpstan) and CmdStanPy.

Both run NUTS and return the same :class:`SamplerResult`, so the rest of
:mod:`rockpipe.bouncing` does not depend on the backend.

Compilation caching
-------------------
* PyStan: httpstan caches every compiled model in its user cache folder
  (``~/.cache/httpstan/<httpstan version>/models/<id>``), keyed by a hash of
  the program code (``httpstan.models.calculate_model_name``). A second
  ``stan.build`` of the same code, in this or any later process, finds the
  model there and does not recompile (measured on the 2-core development
  machine: ~60-90 s the first time, < 1 s afterwards; see docs/bouncing.md).
  httpstan also caches a *fit* made with the same data, seed and sampler
  arguments, and returns it without sampling again.
* CmdStanPy: the program is copied into
  ``~/.cache/rockpipe/cmdstan/<sha256 of the code and CmdStan path>/`` and compiled there
  once; later runs reuse the executable. The CmdStan installation is taken
  from ``$CMDSTAN`` or cmdstanpy's default location; rockpipe never calls
  ``cmdstanpy.install_cmdstan()``.

``backend="auto"`` uses CmdStanPy when cmdstanpy is importable and a CmdStan
installation is found, else PyStan.

Concurrent builds
-----------------
Two processes compiling the same program into the same cache at once
collide (measured: one of two parallel PyStan builds of one program died
with httpstan's ``TAPE_ERROR``). Every build therefore holds an exclusive
:func:`build_lock` (``fcntl.flock``) on ``<cache>/<program key>.lock``,
keyed by the program's cache name: the second process waits, then finds the
compiled model in the cache. Different programs build in parallel.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checks import check_range
from ..errors import InputError, RockpipeError

log = logging.getLogger(__name__)

BACKENDS = ("auto", "pystan", "cmdstanpy")
#: Sampler statistics of :class:`SamplerResult`, with the names ArviZ uses.
STAT_NAMES = {"lp__": "lp", "accept_stat__": "acceptance_rate", "stepsize__": "step_size",
              "treedepth__": "tree_depth", "n_leapfrog__": "n_steps", "divergent__": "diverging",
              "energy__": "energy"}


class BackendError(RockpipeError):
    """No usable Stan backend, or the backend failed (compilation, sampling)."""


def stan_dir() -> Path:
    """Folder of the Stan programs (``$ROCKPIPE_STAN_DIR`` or ``<repo>/stan``)."""
    env = os.environ.get("ROCKPIPE_STAN_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "stan"


def program_code(name: str) -> str:
    """Source of ``stan/<name>.stan``."""
    path = stan_dir() / f"{name}.stan"
    if not path.is_file():
        raise BackendError(f"Stan program {path} not found (set ROCKPIPE_STAN_DIR to the folder of the .stan files)")
    return path.read_text()


@dataclass
class SamplerResult:
    """Draws of one NUTS run, backend-independent.

    ``draws[name]`` has shape ``(chain, draw, *variable_shape)`` for every
    parameter, transformed parameter and generated quantity; ``stats`` holds
    the sampler statistics (chain, draw) named as in :data:`STAT_NAMES`.
    """

    draws: dict[str, np.ndarray]
    stats: dict[str, np.ndarray]
    backend: str
    stan_version: str
    backend_version: str
    max_treedepth: int
    seed: int
    timings: dict[str, float] = field(default_factory=dict)   # build_s, sample_s


def available_backend(backend: str = "auto") -> str:
    """The backend ``backend`` resolves to; raises BackendError if unusable."""
    if backend not in BACKENDS:
        raise BackendError(f"backend = {backend!r} is not allowed: expected one of {', '.join(BACKENDS)}")
    if backend in ("auto", "cmdstanpy"):
        found = find_cmdstan()
        if found is not None:
            return "cmdstanpy"
        if backend == "cmdstanpy":
            raise BackendError("backend 'cmdstanpy' needs the cmdstanpy package and a CmdStan installation "
                               "($CMDSTAN or cmdstanpy's default folder); none was found")
    try:
        import stan  # noqa: F401
    except ImportError as exc:
        raise BackendError(f"PyStan is not importable ({exc}); install pystan>=3.10 or CmdStan + cmdstanpy") from exc
    return "pystan"


def find_cmdstan() -> str | None:
    """Path of a CmdStan installation usable by cmdstanpy, or None (never installs)."""
    try:
        import cmdstanpy
    except ImportError:
        return None
    env = os.environ.get("CMDSTAN")
    if env and Path(env, "makefile").is_file():
        return env
    try:
        return cmdstanpy.cmdstan_path()
    except Exception:   # cmdstanpy raises ValueError when nothing is installed
        return None


def run_nuts(name: str, data: dict, *, chains: int = 4, warmup: int = 500, draws: int = 500,
             seed: int = 1, max_treedepth: int = 10, adapt_delta: float = 0.8,
             backend: str = "auto", init: list | None = None) -> SamplerResult:
    """Compile (or reuse) ``stan/<name>.stan`` and run NUTS on ``data``.

    ``init``: one dict of initial values (constrained, by parameter name) per
    chain; ``None`` lets Stan draw them uniformly in (-2, 2) on the
    unconstrained scale (from ``seed``).
    """
    which = available_backend(backend)
    code = program_code(name)
    if init is not None:
        if len(init) != chains:
            raise BackendError(f"init has {len(init)} entries: expected one per chain ({chains})")
        init = [_plain_data(i) for i in init]
    runner = _run_pystan if which == "pystan" else _run_cmdstanpy
    return runner(code, data, chains=chains, warmup=warmup, draws=draws, seed=int(seed),
                  max_treedepth=max_treedepth, adapt_delta=adapt_delta, init=init)


# --------------------------------------------------------------------- PyStan

#: Longest wait for PyStan to compile a model [s]. PyStan's HTTP client
#: (aiohttp) gives up after its default 5 minutes; a compilation on the
#: shared 2-core machine took 9 min under load, and the abandoned build then
#: left httpstan's cache without its ``stderr.log`` (every later build of
#: that program failed until it was repaired).
BUILD_TIMEOUT_S = 3600.0


#: Interval between two attempts to take a busy build lock [s].
LOCK_POLL_S = 0.5


@contextlib.contextmanager
def build_lock(folder: str | Path, key: str, timeout_s: float = BUILD_TIMEOUT_S):
    """Hold an exclusive lock on ``folder/<key>.lock`` while the block runs.

    ``fcntl.flock`` on a lock file in the build cache folder, one per program
    (``key``: its cache name), so that two processes never compile the same
    program into the same cache at once; the kernel drops the lock when the
    holder exits, even if it crashes, so a stale lock file is harmless.
    Without ``fcntl`` (Windows) the block runs unlocked.

    Parameters
    ----------
    folder : path
        Build cache folder (created if missing).
    key : str
        Program key: letters, digits, ``-``, ``_``, ``.``.
    timeout_s : float
        Longest wait for the lock [s]; :class:`BackendError` after that.

    Yields
    ------
    float
        Time spent waiting for the lock [s].
    """
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", key or ""):
        raise InputError("key", key, "a non-empty name of letters, digits, '-', '_' or '.'")
    check_range("timeout_s", timeout_s, 0.0, unit="s")
    try:
        import fcntl
    except ImportError:          # no flock on this platform: build unlocked, as before
        yield 0.0
        return
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{key}.lock"
    t0 = time.monotonic()
    with open(path, "a+") as fh:
        told = False
        while True:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                waited = time.monotonic() - t0
                if waited > timeout_s:
                    raise BackendError(f"another process has been building {key} for more than "
                                       f"{timeout_s:.0f} s (lock {path}); try again later") from None
                if not told:
                    log.info("waiting for another process building %s (lock %s)", key, path)
                    told = True
                time.sleep(LOCK_POLL_S)
        try:
            yield time.monotonic() - t0
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def pystan_build_key(code: str) -> tuple[Path, str]:
    """(httpstan's model cache folder, model id) of ``code``: where and under which name it is built."""
    import httpstan.cache
    import httpstan.models
    name = httpstan.models.calculate_model_name(code)          # "models/<id>"
    return httpstan.cache.cache_directory() / "models", name.split("/")[-1]


@contextlib.contextmanager
def _http_timeout(seconds: float):
    """Raise aiohttp's default client timeout (read when PyStan opens its session)."""
    import aiohttp
    import aiohttp.client as client
    old = client.DEFAULT_TIMEOUT
    client.DEFAULT_TIMEOUT = aiohttp.ClientTimeout(total=seconds, sock_connect=30)
    try:
        yield
    finally:
        client.DEFAULT_TIMEOUT = old


def build_pystan(code: str, data: dict, seed: int = 1):
    """``stan.build`` (httpstan reuses a cached compiled model)."""
    import asyncio

    import stan
    folder, key = pystan_build_key(code)
    try:
        with build_lock(folder, key), _http_timeout(BUILD_TIMEOUT_S):
            return stan.build(code, data=_plain_data(data), random_seed=int(seed))
    except asyncio.TimeoutError as exc:
        raise BackendError(f"PyStan did not finish compiling the model within {BUILD_TIMEOUT_S:.0f} s") from exc
    except (ValueError, RuntimeError) as exc:
        raise BackendError(f"PyStan could not build the model: {exc}") from exc


class _TolerantIterationRe:
    """Stand-in for ``httpstan.views.iteration_info_re`` whose ``findall`` is never empty.

    httpstan 4.13 reads the Stan logger socket in 8 kB chunks and parses the
    last "Iteration: i / n [p%] (phase)" of a chunk for its progress
    display; when a burst of long messages (e.g. warmup rejection notes)
    cuts such a line in two, its ``findall(...).pop()`` raises
    ``IndexError('pop from empty list')`` and the whole fit is aborted
    (seen in 3 of 8 runs of the 12 x 20 per-impact test under load, the
    same seed failing again on retry). A cut line now reads as iteration 0
    -- the progress display only.
    """

    FALLBACK = b"Iteration: 0 / 1 [  0%]  (Warmup)"

    def __init__(self, pattern):
        self.pattern = pattern

    def findall(self, message):
        return self.pattern.findall(message) or [self.FALLBACK]


@contextlib.contextmanager
def _tolerant_httpstan_progress():
    """Patch httpstan's progress parser (in-process: PyStan runs httpstan in this process)."""
    try:
        import httpstan.views as views
        original = views.iteration_info_re
    except (ImportError, AttributeError):       # another httpstan: nothing to patch
        yield
        return
    views.iteration_info_re = _TolerantIterationRe(original)
    try:
        yield
    finally:
        views.iteration_info_re = original


def pystan_stan_version() -> str:
    import httpstan
    text = (Path(httpstan.__file__).parent / "include" / "stan" / "version.hpp").read_text()
    parts = [re.search(rf"#define STAN_{k} (\d+)", text) for k in ("MAJOR", "MINOR", "PATCH")]
    return ".".join(m.group(1) for m in parts) if all(parts) else "unknown"


def _run_pystan(code, data, *, chains, warmup, draws, seed, max_treedepth, adapt_delta, init=None) -> SamplerResult:
    import httpstan
    import stan

    t0 = time.perf_counter()
    model = build_pystan(code, data, seed)
    t1 = time.perf_counter()
    try:
        with _tolerant_httpstan_progress():
            fit = model.sample(num_chains=chains, num_samples=draws, num_warmup=warmup,
                               max_depth=max_treedepth, delta=adapt_delta,
                               **({"init": init} if init is not None else {}))
    except RuntimeError as exc:
        raise BackendError(f"PyStan sampling failed: {exc}") from exc
    t2 = time.perf_counter()
    out = {pname: _pystan_draws(fit, pname, dims, chains, draws) for pname, dims in zip(fit.param_names, fit.dims)}
    stats = {}
    for sname, arviz_name in STAT_NAMES.items():
        if sname in fit.sample_and_sampler_param_names:
            stats[arviz_name] = _pystan_draws(fit, sname, [], chains, draws)
    _stats_types(stats)
    return SamplerResult(draws=out, stats=stats, backend="pystan", stan_version=pystan_stan_version(),
                         backend_version=f"pystan {stan.__version__}, httpstan {httpstan.__version__}",
                         max_treedepth=max_treedepth, seed=seed,
                         timings={"build_s": t1 - t0, "sample_s": t2 - t1})


def _pystan_draws(fit, name: str, dims, chains: int, draws: int) -> np.ndarray:
    """``fit[name]`` -> (chain, draw, *dims).

    PyStan 3 returns (*dims, draws*chains) where the flat last axis is
    draw-major with the chain index varying fastest (it reshapes its
    (param, draw, chain) store in C order), i.e. flat index = d * chains + c.
    """
    flat = np.asarray(fit[name]).reshape(*dims, draws, chains)
    return np.moveaxis(np.moveaxis(flat, -1, 0), -1, 1)        # (chain, draw, *dims)


# ------------------------------------------------------------------ CmdStanPy

def _run_cmdstanpy(code, data, *, chains, warmup, draws, seed, max_treedepth, adapt_delta, init=None) -> SamplerResult:
    import cmdstanpy

    path = find_cmdstan()
    if path is None:
        raise BackendError("no CmdStan installation found")
    cmdstanpy.set_cmdstan_path(path)
    # keyed by the code and the CmdStan folder: an executable built by another
    # CmdStan (version) is not reused
    digest = hashlib.sha256(f"{code}\0{os.path.realpath(path)}".encode()).hexdigest()[:16]
    folder = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rockpipe" / "cmdstan" / digest
    folder.mkdir(parents=True, exist_ok=True)
    stan_file = folder / "model.stan"
    t0 = time.perf_counter()
    try:
        with build_lock(folder, "model"):
            if not stan_file.exists():
                stan_file.write_text(code)
            model = cmdstanpy.CmdStanModel(stan_file=str(stan_file))   # reuses an up-to-date executable
    except BackendError:
        raise
    except Exception as exc:
        raise BackendError(f"CmdStan could not compile the model: {exc}") from exc
    t1 = time.perf_counter()
    try:
        fit = model.sample(data=_plain_data(data), chains=chains, iter_warmup=warmup, iter_sampling=draws,
                           seed=seed, max_treedepth=max_treedepth, adapt_delta=adapt_delta,
                           show_progress=False, **({"inits": init} if init is not None else {}))
    except Exception as exc:
        raise BackendError(f"CmdStan sampling failed: {exc}") from exc
    t2 = time.perf_counter()
    out = {}
    for vname, arr in fit.stan_variables().items():
        arr = np.asarray(arr)                            # (chains*draws, *dims), chain-major
        out[vname] = arr.reshape(chains, draws, *arr.shape[1:])
    stats = {}
    method = fit.method_variables()
    for sname, arviz_name in STAT_NAMES.items():
        if sname in method:
            # (draws, chains) or (draws, chains, 1) depending on the cmdstanpy version
            stats[arviz_name] = np.asarray(method[sname]).T.reshape(chains, draws)
    _stats_types(stats)
    version = cmdstan_version(path)
    return SamplerResult(draws=out, stats=stats, backend="cmdstanpy", stan_version=version,
                         backend_version=f"cmdstanpy {cmdstanpy.__version__}, CmdStan {version}",
                         max_treedepth=max_treedepth, seed=seed,
                         timings={"build_s": t1 - t0, "sample_s": t2 - t1})


def cmdstan_version(path: str) -> str:
    """Full CmdStan version ("2.27.0") from ``<path>/makefile``.

    ``cmdstanpy.cmdstan_version()`` only gives (major, minor); the full
    string matches what :func:`pystan_stan_version` reports.
    """
    try:
        m = re.search(r"^CMDSTAN_VERSION\s*:?=\s*(\S+)", Path(path, "makefile").read_text(), re.M)
    except OSError:
        m = None
    if m:
        return m.group(1)
    import cmdstanpy
    return ".".join(map(str, cmdstanpy.cmdstan_version() or ())) or "unknown"


def _stats_types(stats: dict) -> None:
    if "diverging" in stats:
        stats["diverging"] = stats["diverging"].astype(bool)
    for key in ("tree_depth", "n_steps"):
        if key in stats:
            stats[key] = stats[key].astype(np.int64)


def _plain_data(data: dict) -> dict:
    """numpy -> lists (both backends serialise data to JSON)."""
    out = {}
    for key, value in data.items():
        if isinstance(value, np.ndarray):
            out[key] = value.tolist()
        elif isinstance(value, np.generic):
            out[key] = value.item()
        else:
            out[key] = value
    return out
