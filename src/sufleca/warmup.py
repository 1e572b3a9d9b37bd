"""Compile the numba kernels once, at set-up: ``python -m sufleca.warmup`` (``scripts/setup.sh`` runs it).

Every kernel is ``@njit(cache=True)``: numba writes its machine code beside the kernel's module
(``__pycache__``, or ``NUMBA_CACHE_DIR`` when set) and a later process loads it instead of
compiling, as long as the module's source is unchanged (numba compares a hash of the file) and the
numba version and CPU are the same. Compiling all of them takes tens of seconds on a laptop CPU;
loading them takes well under one. This aligns the first object of the demo scene once per code
path that reaches a kernel (``WARMUP_CONFIGS``: the default, the other two matchers, the release's
RANSAC, point-agreement verification), so that the first ``sufleca align`` or ``sufleca demo``
after set-up compiles nothing. It then checks that every kernel of ``KERNEL_MODULES`` was run and
is cached, and prints one line. A second run finds everything in the cache (nothing compiled).

Exit 0 when every kernel is ready; 1, naming them, when one was not run or is not cached; 2 with
one line on invalid input (a ``--model`` that cannot be read).
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from typing import Any

# Every module of the package that defines numba kernels (tests/test_startup.py checks the list).
KERNEL_MODULES = ("sufleca.geometry.procrustes", "sufleca.matching.matchers", "sufleca.matching.consistency",
                  "sufleca.matching.clique", "sufleca.robust.ransac", "sufleca.verification.icp")

# The alignment settings whose paths reach every kernel: the default first.
WARMUP_CONFIGS: tuple[Mapping[str, Any], ...] = (
    {},
    {"matcher": {"method": "mutual_nn"}},
    {"matcher": {"method": "nn"}},
    {"ransac": {"sample_size": 7, "refit": False, "use_weights": False, "sampling": "uniform", "scoring": "msac"}},
    {"verify": {"mode": "points"}},
)


@dataclasses.dataclass(frozen=True)
class WarmupReport:
    """What a warm-up found, by kernel (``module.function``): ``compiled`` now (no cache entry for
    a signature it was called with), only ``loaded`` from the cache, ``inside`` the machine code of
    a kernel that was compiled or loaded (a kernel called only from other kernels is linked into
    them: a caller loaded from the cache does not load it again), ``not_run`` (reached neither way,
    so not warmed) and ``uncached`` (a kernel without ``cache=True``: every process compiles it)."""

    compiled: tuple[str, ...]
    loaded: tuple[str, ...]
    inside: tuple[str, ...]
    not_run: tuple[str, ...]
    uncached: tuple[str, ...]
    seconds: float

    @property
    def ok(self) -> bool:
        return not self.not_run and not self.uncached

    def summary(self) -> str:
        n = len(self.compiled) + len(self.loaded) + len(self.inside)
        line = (f"warm-up: {n} numba kernels ready in {self.seconds:.1f} s ({len(self.compiled)} compiled, "
                f"{len(self.loaded)} loaded from the cache, {len(self.inside)} inside those)")
        if self.not_run:
            line += "; not run: " + ", ".join(self.not_run)
        if self.uncached:
            line += "; not cached (cache=True missing): " + ", ".join(self.uncached)
        return line


def kernels(modules: Sequence[str] = KERNEL_MODULES) -> dict[str, Any]:
    """``module.function`` -> numba dispatcher for every kernel defined in ``modules``."""
    from numba.core.dispatcher import Dispatcher

    out: dict[str, Any] = {}
    for name in modules:
        module = importlib.import_module(name)
        for attr, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == name:
                out[f"{name}.{attr}"] = value
    return out


def kernel_report(found: Mapping[str, Any], seconds: float = 0.0) -> WarmupReport:
    """Sort the kernels of ``found`` (``kernels()``) by what this process did with them so far."""
    ran = {name for name, disp in found.items() if disp.stats.cache_misses or disp.stats.cache_hits}
    reached, todo = set(ran), list(ran)
    while todo:  # the kernels a reached kernel calls (global names of its module) are linked into it
        caller = todo.pop()
        module = caller.rpartition(".")[0]
        callees = {f"{module}.{n}" for n in found[caller].py_func.__code__.co_names} & found.keys()
        for name in callees - reached:
            reached.add(name)
            todo.append(name)
    groups: dict[str, list[str]] = {"compiled": [], "loaded": [], "inside": [], "not_run": [], "uncached": []}
    for name, disp in sorted(found.items()):
        stats = disp.stats
        if stats.cache_path is None:
            groups["uncached"].append(name)
        key = ("compiled" if stats.cache_misses else "loaded" if stats.cache_hits
               else "inside" if name in reached else "not_run")
        groups[key].append(name)
    return WarmupReport(**{k: tuple(v) for k, v in groups.items()}, seconds=seconds)


def warm_up(model: str | None = None, configs: Sequence[Mapping[str, Any]] = WARMUP_CONFIGS) -> WarmupReport:
    """Align the demo scene's first object once per entry of ``configs`` (``AlignerConfig`` overrides)
    with the feature model ``model`` (default: the shipped one), render pools in a temporary folder,
    and report on every kernel of ``KERNEL_MODULES``."""
    t0 = time.perf_counter()
    from .config import AlignerConfig
    from .demo import make_demo_frame
    from .models.registry import load_featurizer
    from .pipeline import Aligner
    from .types import Observation

    found = kernels()
    frame, meshes = make_demo_frame()
    ids = [o.instance_id for o in frame.objects if (frame.masks == o.instance_id).any()]
    observation = Observation(frame.rgb, frame.depth, frame.masks == ids[0], frame.camera)
    featurizer = load_featurizer(model)
    with tempfile.TemporaryDirectory(prefix="sufleca-warmup-") as pools:
        for overrides in configs:
            aligner = Aligner(AlignerConfig.from_dict(dict(overrides)), model=featurizer, pool_cache=pools)
            aligner.align(observation, meshes[ids[0]])
    return kernel_report(found, time.perf_counter() - t0)


def main(argv: Sequence[str] | None = None) -> int:
    import argparse
    import os

    from .errors import SuflecaError

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the sufleca command does, before torch is imported
    parser = argparse.ArgumentParser(prog="python -m sufleca.warmup",
                                     description="Compile and cache the numba kernels (run once at set-up).")
    parser.add_argument("--model", default=None, help="feature model name or path (default: the shipped model)")
    args = parser.parse_args(argv)
    try:
        report = warm_up(args.model)
    except SuflecaError as exc:
        print(f"warm-up: error: {exc}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
