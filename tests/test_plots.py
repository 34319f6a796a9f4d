"""The hub's pictures, as PNG for the report and SVG for the web.

One panel per quantity (memory never shares an axis with a loss), scores as points with
intervals, the matrix as a coloured grid.
"""

from __future__ import annotations

from modhub.artifacts import Manifest
from modhub.hub import plots

CURVE = {"windows": 2, "points": [
    {"step": s, "bc_loss": 1.0 / s, "q_loss": -2.0 / s, "actor_loss": 0.5, "critic_loss": 0.3 / s, "q": 30.0 + s,
     "td_target": 31.0 + s, "eta": 1.0, "mem/peak_rss_mb": 557.0, "time/step_ms": 8.0, "time/sample_ms": 0.5}
    for s in (10, 20)]}
EVALS = {"points": [{"step": 20, "eval/return": 120.0, "eval/score": 11.0, "eval/score_ci95_low": 9.0,
                     "eval/score_ci95_high": 13.0}]}


def _manifest() -> Manifest:
    return Manifest(kind="diffusion", details={"curve": CURVE, "evals": EVALS})


def test_curve_is_one_panel_per_quantity() -> None:
    series = plots.curve_series(_manifest())
    assert series["steps/s"] == ([10.0, 20.0], [125.0, 125.0])  # derived from time/step_ms
    panels = {p.title: sorted(p.series) for p in plots.curve_panels(series)}
    assert panels == {
        "BC and Q losses": ["actor_loss", "bc_loss", "q_loss"], "critic loss": ["critic_loss"],
        "Q and TD target": ["q", "td_target"], "evaluation score": ["eval/score"],
        "evaluation return": ["eval/return"], "memory": ["mem/peak_rss_mb"], "training speed": ["steps/s"],
        "other": ["eta"]}
    fig = plots.curve_figure(_manifest(), "diffusion/x:v1")
    assert fig is not None
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert len(visible) == 8
    losses = next(ax for ax in visible if ax.get_title() == "BC and Q losses")
    assert losses.get_ylim()[1] < 10  # not flattened by the 557 MiB of the memory panel
    assert plots.curve_figure(Manifest(kind="guidance"), "g") is None


def test_scores_and_matrix_figures_render_to_png_and_svg(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pts = [plots.ScorePoint("policy/a:v1", "hopper-medium / gfdt", 40.0, 35.0, 45.0),
           plots.ScorePoint("policy/b:v1", "hopper-medium / joint", 42.0, 30.0, 54.0)]
    fig = plots.scores_figure(pts)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["policy/a:v1", "policy/b:v1"]
    assert sorted(t.get_text() for t in ax.get_legend().get_texts()) == ["hopper-medium / gfdt",
                                                                         "hopper-medium / joint"]
    plots.save_png(fig, tmp_path / "s.png")
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    svg = plots.to_svg(plots.matrix_figure(["guidance/g:v1"], ["diffusion/d:v1", "diffusion/e:v1"],
                                           {"guidance/g:v1": {"diffusion/d:v1": "PASS", "diffusion/e:v1": "FAIL"}}))
    assert svg.startswith("<svg") and "PASS" in svg and "FAIL" in svg
