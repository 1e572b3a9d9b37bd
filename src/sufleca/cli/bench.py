"""``sufleca bench synthetic``: the synthetic benchmark over a frame dataset (``sufleca data make``).

``sufleca bench synthetic --data DIR [--variant NAME ...] [--limit N] --out DIR [--model M]
[--results DIR]`` aligns every annotated instance with each variant (export phase, reused when the
config hash matches), scores the exports, prints the accuracy, median-error, timing and ablation
tables, and writes ``synthetic_<split>.json`` and ``accuracy_vs_threshold.png`` into ``--out``
(and the JSON into ``--results`` too, e.g. ``bench/results``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ..eval.benchmark import ON_STALE, make_aligner_factory, run_benchmark
from ..eval.variants import VARIANTS


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bench", help="benchmarks over datasets", description="Benchmarks over datasets.")
    sub = p.add_subparsers(dest="bench_mode", metavar="BENCHMARK", required=True)
    s = sub.add_parser("synthetic", help="align and score every instance of a frame dataset, per variant",
                       description="The synthetic benchmark: export predictions per variant, then score them.")
    s.add_argument("--data", required=True, help="dataset folder written by `sufleca data make`")
    s.add_argument("--variant", nargs="+", default=None, choices=list(VARIANTS), metavar="NAME",
                   help=f"variants to run (default all: {', '.join(VARIANTS)})")
    s.add_argument("--limit", type=int, default=None, help="only the first N annotated instances")
    s.add_argument("--out", required=True, help="output folder (exports, summary JSON, plots, render pools)")
    s.add_argument("--model", default=None, help="feature model under test (default: the packaged model)")
    s.add_argument("--device", default="cpu", help="torch device of the feature model")
    s.add_argument("--pool-cache", default=None, help="render-pool cache folder (default: OUT/pools)")
    s.add_argument("--results", default=None, help="also write synthetic_<split>.json into this folder")
    s.add_argument("--on-stale", choices=ON_STALE, default="rebuild",
                   help="what to do with an export made with another config hash: rebuild (default) or error")
    s.add_argument("--seed", type=int, default=0, help="seed of the untrained variant's weights")
    s.add_argument("--name", default=None,
                   help="results file name synthetic_NAME.json (default: the dataset's split, e.g. test)")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..data.dataset import FrameDataset
    from ..eval.report import benchmark_report
    from ..io import check_writable_dir

    if args.limit is not None and args.limit < 1:
        raise InputError(f"--limit must be >= 1, got {args.limit}")
    out = check_writable_dir(args.out, "--out")
    check_writable_dir(args.pool_cache or out / "pools", "--pool-cache")
    if args.results:
        check_writable_dir(args.results, "--results")
    dataset = FrameDataset(args.data)
    factory = make_aligner_factory(args.model, device=args.device,
                                   pool_cache=args.pool_cache or out / "pools", seed=args.seed)
    summary = run_benchmark(dataset, out, variants=args.variant, limit=args.limit, aligner_factory=factory,
                            on_stale=args.on_stale, results_dir=args.results, progress=not args.no_progress,
                            model_label=args.model or "default", result_name=args.name)
    print(benchmark_report(summary))
    name = f"synthetic_{args.name or summary['split']}.json"
    print(f"wrote {out / name} and {out / 'accuracy_vs_threshold.png'}"
          + (f"; {Path(args.results) / name}" if args.results else ""))
    return 0
