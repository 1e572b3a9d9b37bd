"""Text tables and PNG plots of evaluation results (``protocol.Evaluation``, benchmark summaries).

Tables are plain monospace text (GitHub-markdown pipes) so that they print in a terminal and paste
into a README. Plots use matplotlib's object API (no pyplot global state) with the Agg canvas.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..types import TIMING_KEYS
from .errors import AccuracyConfig
from .protocol import Evaluation
from .variants import LADDERS


def format_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 1) -> str:
    """A markdown table; floats with ``digits`` decimals, ``None`` and inf as "-" and "inf"; numeric
    columns right-aligned, the others left-aligned."""
    def cell(x: Any) -> str:
        if x is None:
            return "-"
        if isinstance(x, float):
            if math.isinf(x):
                return "inf"
            return f"{x:.{digits}f}"
        return str(x)

    body = [[cell(x) for x in r] for r in rows]
    numeric = [all(isinstance(r[i], (int, float)) or r[i] is None for r in rows) if rows else False
               for i in range(len(headers))]
    widths = [max(len(str(h)), *(len(r[i]) for r in body)) if body else len(str(h)) for i, h in enumerate(headers)]
    lines = ["| " + " | ".join(str(h).ljust(w) for h, w in zip(headers, widths)) + " |",
             "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    for r in body:
        lines.append("| " + " | ".join((c.rjust(w) if numeric[i] else c.ljust(w))
                                       for i, (c, w) in enumerate(zip(r, widths))) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- scene eval
def evaluation_table(ev: Evaluation) -> str:
    """Per-category accuracy of an ``Evaluation`` with the category and instance averages."""
    rows: list[list[Any]] = [[c, v.n_gt, v.n_correct, v.accuracy] for c, v in ev.per_category.items()]
    rows.append(["cat. (mean over classes)", ev.n_gt, ev.n_correct, ev.cat_acc])
    rows.append(["inst. (mean over instances)", ev.n_gt, ev.n_correct, ev.inst_acc])
    return format_table(["category", "GT", "correct", "accuracy %"], rows)


# ---------------------------------------------------------------------------------------------- benchmark
def _categories(variants: Mapping[str, Mapping[str, Any]]) -> list[str]:
    cats: list[str] = []
    for v in variants.values():
        for c in v["per_category"]:
            if c not in cats:
                cats.append(c)
    return sorted(cats)


def accuracy_table(variants: Mapping[str, Mapping[str, Any]]) -> str:
    """Rows: variants; columns: accuracy % per category, cat., inst."""
    cats = _categories(variants)
    rows = [[name, *[v["per_category"].get(c) for c in cats], v["cat_acc"], v["inst_acc"]]
            for name, v in variants.items()]
    return format_table(["variant", *cats, "cat.", "inst."], rows)


def median_error_table(variants: Mapping[str, Mapping[str, Any]]) -> str:
    """Rows: (variant, category | all); columns: median translation (cm), rotation (°), scale (%)."""
    rows = []
    for name, v in variants.items():
        for cat, m in v["median_errors"].items():
            rows.append([name, cat, _inf_if_none(m["translation_cm"]), _inf_if_none(m["rotation_deg"]),
                         _inf_if_none(m["scale_pct"])])
    return format_table(["variant", "category", "t (cm)", "R (deg)", "s (%)"], rows)


def _inf_if_none(x: float | None) -> float:
    return math.inf if x is None else float(x)


def timing_table(variants: Mapping[str, Mapping[str, Any]]) -> str:
    """Rows: variants; columns: median per-instance milliseconds per stage."""
    rows = [[name, *[v["per_instance_ms"].get(k, 0.0) for k in TIMING_KEYS]] for name, v in variants.items()]
    return format_table(["variant", *[f"{k} ms" for k in TIMING_KEYS]], rows)


def ablation_table(variants: Mapping[str, Mapping[str, Any]], names: Sequence[str] | None = None) -> str:
    """Rows: variants (``names`` in that order, those present; default all) with their description;
    columns: cat., inst., failures."""
    rows = []
    for name in names if names is not None else list(variants):
        if name not in variants:
            continue
        v = variants[name]
        failed = sum(n for s, n in v.get("status_counts", {}).items() if s != "ok")
        rows.append([name, v.get("description", ""), v["cat_acc"], v["inst_acc"], failed])
    return format_table(["variant", "what", "cat.", "inst.", "failed"], rows)


def benchmark_report(summary: Mapping[str, Any]) -> str:
    """All the benchmark tables of a ``run_benchmark`` summary, with headings."""
    v = summary["variants"]
    head = (f"synthetic benchmark, split {summary.get('split')!r}, seed {summary.get('seed')}, "
            f"{summary.get('n_instances')} instances in {summary.get('n_frames')} frames, "
            f"model {summary.get('model', 'default')!r}")
    parts = [head, "", "Accuracy (%, 20 cm / 20 deg / 20 %):", accuracy_table(v), "",
             "Median errors (failures count as infinite):", median_error_table(v), "",
             "Median per-instance time by stage (ms, aligned instances):", timing_table(v), "",
             "All variants:", ablation_table(v)]
    for title, names in LADDERS.items():
        if sum(n in v for n in names) >= 2:
            parts += ["", f"Ablation ladder, {title}:", ablation_table(v, names)]
    return "\n".join(parts)


def plot_accuracy_curves(curves: Mapping[str, Mapping[str, Mapping[str, Sequence[float]]]], path: str | Path,
                         config: AccuracyConfig | None = None, which: str = "cat_acc") -> Path:
    """PNG of accuracy (``which``: "cat_acc" or "inst_acc") as each threshold sweeps, one panel per
    threshold (translation cm, rotation °, scale %), one curve per variant, the other two thresholds
    at ``config``'s values."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    c = config or AccuracyConfig()
    fig = Figure(figsize=(12, 3.8), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3, sharey=True)
    others = {"translation": f"R ≤ {c.max_rotation_deg:g}°, s ≤ {c.max_scale_pct:g}%",
              "rotation": f"t ≤ {100 * c.max_translation_m:g} cm, s ≤ {c.max_scale_pct:g}%",
              "scale": f"t ≤ {100 * c.max_translation_m:g} cm, R ≤ {c.max_rotation_deg:g}°"}
    units = {"translation": "translation threshold (cm)", "rotation": "rotation threshold (°)",
             "scale": "scale threshold (%)"}
    for ax, name in zip(axes, ("translation", "rotation", "scale")):
        for variant, cv in curves.items():
            ax.plot(cv[name]["thresholds"], cv[name][which], marker=".", markersize=3, label=variant)
        ax.set_xlabel(units[name])
        ax.set_title(others[name], fontsize=9)
        ax.grid(alpha=0.3)
        ax.set_ylim(0, 100)
    axes[0].set_ylabel("category-averaged accuracy (%)" if which == "cat_acc" else "instance accuracy (%)")
    axes[-1].legend(fontsize=8, loc="best")
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, format="png")
    return p
