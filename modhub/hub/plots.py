"""The hub's pictures: learning curves, evaluation scores, the compatibility matrix.

They are drawn once for both `modhub report` (PNG files) and the server's web pages (inline SVG).

Why panels: a training run records quantities on very different scales (losses near 1, Q values
in the hundreds, peak memory in MiB, step times in ms); one shared axis flattens all but the
largest to a line at 0. A curve is therefore one panel per quantity: the policy's losses (BC, Q,
actor), the critic's losses, Q with its TD target, the evaluation score with its 95 % interval
(``details.evals``), memory, and training speed (steps/s from ``time/step_ms``); anything else
gets an "other" panel. Scores are points with 95 % intervals, grouped by dataset and mode (not a
table rendered as an image); the matrix is a coloured PASS/WARN/FAIL grid.

matplotlib is imported lazily (the ``plot`` extra); every function raises MissingDependency
without it.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from modhub.artifacts import Manifest
from modhub.errors import MissingDependency

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: ``details`` keys where training records its learning curve and its periodic evaluations.
CURVE_KEY = "curve"
EVALS_KEY = "evals"

#: One colour per verdict, for the PNG grid and the web page's heat map alike.
VERDICT_COLOURS: dict[str, str] = {"PASS": "#2e7d32", "WARN": "#f9a825", "FAIL": "#c62828"}
MISSING_COLOUR = "#e0e0e0"

Series = dict[str, tuple[list[float], list[float]]]

#: (panel title, y label, which metric names it shows), in drawing order; the first match wins.
PANELS: tuple[tuple[str, str, Callable[[str], bool]], ...] = (
    ("BC and Q losses", "loss", lambda k: k in ("bc_loss", "q_loss", "actor_loss")),
    ("critic loss", "loss", lambda k: k in ("critic_loss", "value_loss")),
    ("Q and TD target", "value", lambda k: k in ("q", "v", "td_target") or k.startswith("q/")),
    ("evaluation score", "normalised score", lambda k: k in ("eval/score",)),
    ("evaluation return", "return", lambda k: k in ("eval/return",)),
    ("memory", "MiB", lambda k: k.startswith("mem/")),
    ("training speed", "steps/s", lambda k: k == "steps/s"),
)
#: Recorded but drawn another way (the score's interval) or derived (steps/s from step time).
_HIDDEN = ("eval/score_ci95_low", "eval/score_ci95_high", "time/step_ms", "time/sample_ms")


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MissingDependency(f"drawing needs matplotlib ({exc}): pip install 'modhub[plot]'") from None
    return plt


def _points(m: Manifest, key: str) -> list[dict[str, Any]]:
    block = m.details.get(key)
    rows = block.get("points") if isinstance(block, dict) else None
    return [r for r in rows if isinstance(r, dict) and isinstance(r.get("step"), int | float)] \
        if isinstance(rows, list) else []


def curve_series(m: Manifest) -> Series:
    """Metric name -> (steps, values) from what training recorded.

    Read from ``details.curve.points`` (evenly spaced log windows) and ``details.evals.points``
    (periodic evaluations); the step time becomes ``steps/s``.
    """
    out: Series = {}
    for row in [*_points(m, CURVE_KEY), *_points(m, EVALS_KEY)]:
        step = float(row["step"])
        for name, val in row.items():
            if name == "step" or isinstance(val, bool) or not isinstance(val, int | float):
                continue
            if name == "time/step_ms":
                if val > 0:
                    xs, ys = out.setdefault("steps/s", ([], []))
                    xs.append(step)
                    ys.append(1000.0 / float(val))
                continue
            xs, ys = out.setdefault(name, ([], []))
            xs.append(step)
            ys.append(float(val))
    return out


@dataclass(frozen=True)
class Panel:
    """One axis of a curve figure: its title, its y label, and the series drawn on it.

    One panel per quantity (see :data:`PANELS`), so series on very different scales never share
    an axis.
    """

    title: str
    ylabel: str
    series: Series


def curve_panels(series: Series) -> list[Panel]:
    """The series split into one panel per quantity (see :data:`PANELS`), empty panels left out."""
    groups: list[tuple[str, str, Series]] = [(t, y, {}) for t, y, _ in PANELS]
    other: Series = {}
    for name, xy in sorted(series.items()):
        if name in _HIDDEN:
            continue
        for (_, _, match), (_, _, bucket) in zip(PANELS, groups, strict=True):
            if match(name):
                bucket[name] = xy
                break
        else:
            other[name] = xy
    panels = [Panel(t, y, s) for t, y, s in groups if s]
    if other:
        panels.append(Panel("other", "value", other))
    return panels


def curve_figure(m: Manifest, title: str) -> Figure | None:
    """The learning curve of one version, one panel per quantity; None when nothing was recorded."""
    series = curve_series(m)
    panels = curve_panels(series)
    if not panels:
        return None
    plt = _pyplot()
    cols = 2 if len(panels) > 1 else 1
    rows = (len(panels) + cols - 1) // cols
    fig: Figure  # plt is untyped here (imported lazily)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 2.6 * rows), squeeze=False)
    for ax, panel in zip(axes.flat, panels, strict=False):
        for label, (xs, ys) in panel.series.items():
            ax.plot(xs, ys, label=label, marker="o" if len(xs) < 3 else None, markersize=3)
            if label == "eval/score" and "eval/score_ci95_low" in series:
                lo, hi = series["eval/score_ci95_low"], series["eval/score_ci95_high"]
                ax.fill_between(lo[0], lo[1], hi[1], alpha=0.25, label="95 % interval")
        ax.set_title(panel.title, fontsize=9)
        ax.set_ylabel(panel.ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if len(panel.series) > 1 or panel.title == "evaluation score":
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("gradient step", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


@dataclass(frozen=True)
class ScorePoint:
    """One evaluation for the scores figure.

    Its label, its group (dataset and mode), and the mean D4RL-normalised score with its 95 %
    interval.
    """

    label: str
    group: str
    mean: float
    low: float
    high: float


def scores_figure(points: Sequence[ScorePoint], title: str = "evaluation scores") -> Figure:
    """Scores as points with 95 % interval bars, one row per evaluation, grouped by dataset and mode."""
    plt = _pyplot()
    ordered = sorted(points, key=lambda p: (p.group, p.label))
    groups = sorted({p.group for p in ordered})
    colours = plt.get_cmap("tab10")
    fig: Figure  # plt is untyped here (imported lazily)
    fig, ax = plt.subplots(figsize=(8, 0.9 + 0.32 * max(len(ordered), 1)))
    for i, p in enumerate(ordered):
        c = colours(groups.index(p.group) % 10)
        ax.errorbar(p.mean, i, xerr=[[p.mean - p.low], [p.high - p.mean]], fmt="o", color=c, capsize=3,
                    label=p.group if p.group not in ax.get_legend_handles_labels()[1] else None)
    ax.set_yticks(range(len(ordered)), [p.label for p in ordered], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("D4RL-normalised score (mean, 95 % interval)", fontsize=8)
    ax.grid(axis="x", alpha=0.3)
    if ordered:  # beside the axes, never over a point
        ax.legend(fontsize=7, title="dataset / mode", title_fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def matrix_figure(guidance: Sequence[str], diffusion: Sequence[str], verdicts: Mapping[str, Mapping[str, str]],
                  title: str = "compatibility (guidance x diffusion)") -> Figure:
    """The compatibility matrix as a coloured grid: rows guidance, columns diffusion models."""
    plt = _pyplot()
    from matplotlib.colors import to_rgb

    grid = [[to_rgb(VERDICT_COLOURS.get(verdicts.get(g, {}).get(d, ""), MISSING_COLOUR)) for d in diffusion]
            for g in guidance]
    fig: Figure  # plt is untyped here (imported lazily)
    fig, ax = plt.subplots(figsize=(1.6 + 0.9 * max(len(diffusion), 1), 1.2 + 0.45 * max(len(guidance), 1)))
    if guidance and diffusion:
        ax.imshow(grid, aspect="auto")
        for i, g in enumerate(guidance):
            for j, d in enumerate(diffusion):
                ax.text(j, i, verdicts.get(g, {}).get(d, "-"), ha="center", va="center", fontsize=7, color="white")
    ax.set_xticks(range(len(diffusion)), list(diffusion), rotation=35, ha="right", fontsize=7)
    ax.set_yticks(range(len(guidance)), list(guidance), fontsize=7)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def save_png(fig: Figure, path: Any, dpi: int = 110) -> None:
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    _pyplot().close(fig)


def to_svg(fig: Figure) -> str:
    """The figure as an inline ``<svg>`` element (for a web page)."""
    plt = _pyplot()
    buf = io.StringIO()
    with plt.rc_context({"svg.fonttype": "none"}):  # text stays text: searchable, selectable, small
        fig.savefig(buf, format="svg", bbox_inches="tight")
    plt.close(fig)
    text = buf.getvalue()
    return text[text.index("<svg"):]
