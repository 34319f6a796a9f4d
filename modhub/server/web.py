"""The hub's web pages, rendered on the server (no Node build, no external assets).

The pages: artifacts with filters, one version, the lineage graph, the compatibility matrix,
evaluations, learning curves.

Pictures come from :mod:`modhub.hub.plots` (the same code draws ``modhub report``'s PNGs), as
inline SVG; the lineage graph is drawn here as SVG (layered by kind: dataset -> normstats ->
guidance -> diffusion -> policy; frozen guidance edges dashed); the matrix is an HTML table
coloured by verdict, with each cell's distances on hover and a link to its report. A few lines
of JavaScript sort the evaluations table. Pages authenticate like the API: a token cookie set by
``/login`` (or anonymous reads when the server allows them).
"""

from __future__ import annotations

import html
import json
import urllib.parse
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import HTMLResponse, RedirectResponse, Response
from starlette.routing import Route

from modhub.artifacts.manifest import KINDS, Manifest
from modhub.errors import AuthRequired, ModhubError, PermissionDenied
from modhub.hub import plots
from modhub.registry import ArtifactVersion, LineageEntry
from modhub.server import API_PREFIX

if TYPE_CHECKING:
    from modhub.server.api import Server

#: Columns of the lineage graph, left to right.
LAYERS: tuple[str, ...] = ("dataset", "normstats", "guidance", "diffusion", "policy")
MAX_GRAPH_NODES = 300

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#212121;background:#fafafa}
header{background:#263238;color:#fff;padding:.6em 1.2em;display:flex;gap:1.4em;align-items:center}
header a{color:#eceff1;text-decoration:none}header a.brand{font-weight:700;font-size:1.1em}
main{padding:1em 1.4em}table{border-collapse:collapse;background:#fff}
th,td{border:1px solid #e0e0e0;padding:.3em .6em;text-align:left;font-size:.9em;vertical-align:top}
th{background:#eceff1}th.sortable{cursor:pointer}code,pre{font-family:ui-monospace,Menlo,monospace;font-size:.85em}
pre{background:#fff;border:1px solid #e0e0e0;padding:.6em;overflow:auto;max-height:30em}
.cell{color:#fff;text-align:center;font-weight:600;min-width:4em}.cell a{color:#fff;text-decoration:none}
.PASS{background:#2e7d32}.WARN{background:#f9a825}.FAIL{background:#c62828}.none{background:#e0e0e0}
form.filters{display:flex;gap:.8em;flex-wrap:wrap;align-items:end;margin-bottom:1em}
form.filters label{display:flex;flex-direction:column;font-size:.8em}.muted{color:#757575}
.figure svg{max-width:100%;height:auto;background:#fff}
"""

SORT_JS = """
document.querySelectorAll('table.sortable').forEach(function(t){
 t.querySelectorAll('th').forEach(function(th,i){th.classList.add('sortable');th.addEventListener('click',function(){
  var rows=Array.from(t.tBodies[0].rows),asc=th.dataset.asc!=='1';th.dataset.asc=asc?'1':'0';
  rows.sort(function(a,b){var x=a.cells[i].dataset.v||a.cells[i].textContent,
   y=b.cells[i].dataset.v||b.cells[i].textContent;
   var nx=parseFloat(x),ny=parseFloat(y);var c=(!isNaN(nx)&&!isNaN(ny))?nx-ny:x.localeCompare(y);return asc?c:-c;});
  rows.forEach(function(r){t.tBodies[0].appendChild(r);});});});});
"""


def e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def q(**params: Any) -> str:
    return urllib.parse.urlencode({k: v for k, v in params.items() if v not in (None, "")})


def page(title: str, body: str) -> HTMLResponse:
    nav = "".join(f'<a href="{href}">{name}</a>' for href, name in (
        ("/", "artifacts"), ("/lineage", "lineage"), ("/compat", "compatibility"), ("/evals", "evaluations"),
        ("/curves", "learning curves")))
    return HTMLResponse(f"<!doctype html><html lang=en><head><meta charset=utf-8><title>{e(title)} · modhub</title>"
                        f"<style>{CSS}</style></head><body><header><a class=brand href='/'>modhub</a>{nav}</header>"
                        f"<main><h1>{e(title)}</h1>{body}</main><script>{SORT_JS}</script></body></html>")


def vlink(ref: str, text: str | None = None) -> str:
    return f'<a href="/v?{q(ref=ref)}">{e(text or ref)}</a>'


def _facts(v: ArtifactVersion) -> str:
    m = v.manifest
    return " ".join(x for x in (m.algo or "", m.env_id or "", f"obs={m.obs_dim}" if m.obs_dim else "",
                                f"act={m.act_dim}" if m.act_dim else "") if x)


# ---------------------------------------------------------------------------------------------- pages


def artifacts_page(server: Server, request: Request) -> HTMLResponse:
    reg = server.registry
    params = request.query_params
    kind = params.get("kind") or None
    env = params.get("env") or None
    algo = params.get("algo") or None
    dataset = params.get("dataset") or None
    everything = reg.ls(latest_only=False)
    datasets = {v.name: v.manifest.dataset_digest for v in everything if v.kind == "dataset"}
    digest = None
    if dataset:
        digest = datasets.get(dataset) or next((v.sha256 for v in everything if v.kind == "dataset"
                                                and v.name == dataset), None)
    versions = [v for v in reg.ls(kind if kind in KINDS else None, env_id=env, algo=algo)
                if not dataset or v.manifest.dataset_digest == digest or (v.kind == "dataset" and v.name == dataset)]

    def select(name: str, label: str, options: Sequence[str], chosen: str | None) -> str:
        opts = "".join(f'<option value="{e(o)}"{" selected" if o == chosen else ""}>{e(o)}</option>'
                       for o in options)
        return f'<label>{e(label)}<select name="{name}"><option value="">any</option>{opts}</select></label>'

    envs = sorted({v.manifest.env_id for v in everything if v.manifest.env_id})
    algos = sorted({v.manifest.algo for v in everything if v.manifest.algo})
    form = (f'<form class=filters method=get>{select("kind", "kind", KINDS, kind)}'
            f'{select("env", "environment", envs, env)}'
            f'{select("algo", "algorithm", algos, algo)}{select("dataset", "dataset", sorted(datasets), dataset)}'
            '<button type=submit>filter</button></form>')
    rows = "".join(
        f"<tr><td>{vlink(v.ref)}</td><td>{e(v.kind)}</td><td>{e(', '.join(v.aliases))}</td>"
        f"<td><code>{e(v.sha256[:12])}</code></td><td data-v='{v.size}'>{v.size}</td><td>{e(_facts(v))}</td>"
        f"<td>{e(v.created_by or '-')}</td><td>{v.created_at:%Y-%m-%d %H:%M}</td></tr>" for v in versions)
    table = ("<table class=sortable id=artifacts><thead><tr><th>ref</th><th>kind</th><th>aliases</th><th>sha256</th>"
             "<th>bytes</th><th>facts</th><th>by</th><th>created (UTC)</th></tr></thead>"
             f"<tbody>{rows}</tbody></table>") if versions else "<p class=muted>no artifacts match</p>"
    return page("artifacts", form + table)


def version_page(server: Server, request: Request) -> HTMLResponse:
    from modhub.server.api import ref_param

    ref = ref_param(request)
    assert ref is not None
    d = server.registry.show(ref)
    v = d.version
    m = v.manifest
    facts = [("ref", v.ref), ("sha256", v.sha256), ("size", f"{v.size} bytes"), ("status", v.status),
             ("created", f"{v.created_at:%Y-%m-%d %H:%M:%S} UTC"), ("created by", v.created_by or "- (local)"),
             ("aliases", ", ".join(v.aliases) or "-")]
    body = "<table>" + "".join(f"<tr><th>{e(k)}</th><td>{e(val)}</td></tr>" for k, val in facts) + "</table>"
    if v.status == "ready":
        body += (f'<p><a id=download href="{API_PREFIX}/blob?{q(ref=v.pinned_ref)}">download '
                 f'{e(v.name)}-v{v.version}.safetensors</a> · <a href="/lineage?{q(ref=v.ref)}">lineage graph</a></p>')
    card = card_rows(m)
    if card:
        body += ("<h2>how it was made</h2><table id=card>"
                 + "".join(f"<tr><th>{e(k)}</th><td>{e(val)}</td></tr>" for k, val in card) + "</table>")
    body += _version_evals(server, v)
    if m.metrics:
        body += "<h2>metrics</h2><table>" + "".join(f"<tr><th>{e(k)}</th><td>{val:.6g}</td></tr>"
                                                     for k, val in sorted(m.metrics.items())) + "</table>"
    if d.parents or d.children:
        body += "<h2>lineage</h2><ul>"
        body += "".join(f"<li>{e(x.relation)} ← {vlink(x.parent_ref)}{_frozen_note(x)}</li>" for x in d.parents)
        body += "".join(f"<li>{vlink(x.child_ref)} ({e(x.relation)})</li>" for x in d.children)
        body += "</ul>"
    body += "<h2>alias history</h2>"
    if d.alias_history:
        body += ("<table><tr><th>alias</th><th>from</th><th>to</th><th>by</th><th>at (UTC)</th></tr>"
                 + "".join(f"<tr><td>{e(a.alias)}</td><td>{_vn(a.old_version)}</td><td>{_vn(a.new_version)}</td>"
                           f"<td>{e(a.actor or '- (local)')}</td><td>{a.at:%Y-%m-%d %H:%M:%S}</td></tr>"
                           for a in d.alias_history) + "</table>")
    else:
        body += "<p class=muted>no alias of this artifact was ever set</p>"
    fig = _curve_svg(v)
    if fig:
        body += f"<h2>learning curves</h2><div class=figure>{fig}</div>"
    text = json.dumps(m.model_dump(mode="json"), indent=1, sort_keys=True)
    body += f"<h2>manifest</h2><pre id=manifest>{e(text)}</pre>"
    return page(v.ref, body)


def card_rows(m: Manifest) -> list[tuple[str, str]]:
    """A trained artifact's model card: what made it and how well it scored while training.

    Why: the manifest holds all of it (recipe, mode, data digest, seed, budget, code version, the
    curve's last evaluation), but as one long JSON document; a team member choosing a checkpoint
    asks these questions first, as a Hugging Face model card or an MLflow run page answers them.
    Only what the manifest records is shown: a row whose fact is missing is left out.
    """
    rows: list[tuple[str, str]] = []
    t = m.training or {}
    recipe = " ".join(str(x) for x in (m.algo, t.get("mode")) if x)
    if recipe:
        rows.append(("recipe", recipe))
    if m.env_id:
        rows.append(("environment", f"{m.env_id} (obs {m.obs_dim}, act {m.act_dim})"))
    if m.dataset_digest:
        rows.append(("dataset digest", m.dataset_digest[:12]))
    members = _mapping(m.details.get("members"))
    if m.seed is not None:
        seeds = members.get("seeds")
        of = f" (one member of a stacked run of seeds {', '.join(map(str, seeds))})" \
            if members.get("stacked") and isinstance(seeds, list) else ""
        rows.append(("seed", f"{m.seed}{of}"))
    steps = _mapping(t.get("loop")).get("steps")
    if _is_int(steps):
        rows.append(("training steps", f"{steps:,}"))
    evals = _mapping(m.details.get("evals"))
    points = evals.get("points")
    last = _mapping(points[-1]) if isinstance(points, list) and points else {}
    score, step, episodes = last.get("eval/score"), last.get("step"), evals.get("episodes")
    if _is_real(score) and _is_int(step):
        rows.append(("last curve point", f"{score:.1f} D4RL-normalised at step {step:,}"
                     + (f" ({episodes} episodes)" if _is_int(episodes) else "")))
    summary = _mapping(_mapping(m.details.get("dataset")).get("summary")) if m.kind == "dataset" else {}
    size, episodes, own = summary.get("size"), summary.get("episodes"), summary.get("normalized_mean")
    if _is_int(size):
        rows.append(("transitions", f"{size:,}" + (f" in {episodes:,} episodes" if _is_int(episodes) else "")
                     + (f"; the data's own score: {own:.1f} D4RL-normalised" if _is_real(own) else "")))
    if m.code_version:
        rows.append(("code version", m.code_version))
    return rows


def _mapping(x: object) -> Mapping[str, Any]:
    """``x`` if it is a mapping, else an empty one: ``details`` is free-form, a foreign manifest's may differ."""
    return x if isinstance(x, Mapping) else {}


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_real(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _version_evals(server: Server, v: ArtifactVersion) -> str:
    """The stored evaluations this version takes part in (as the diffusion model, a guidance, or the policy)."""
    try:
        if v.kind == "diffusion":
            records = server.hub.eval_ls(diffusion=v.pinned_ref)
        elif v.kind == "guidance":
            records = server.hub.eval_ls(guidance=v.pinned_ref)
        elif v.kind == "policy":
            records = server.hub.eval_ls(v.pinned_ref)
        else:
            return ""
    except ModhubError as exc:  # a policy whose parts are gone: say so, the page still renders
        return f"<h2>evaluations</h2><p class=muted>{e(str(exc))}</p>"
    if not records:
        return "<h2>evaluations</h2><p class=muted>none stored (`modhub eval` stores them)</p>"
    rows = "".join(
        f"<tr><td>{e(r.policy_ref or r.parts)}</td><td>{e(r.env_id)}</td>"
        f"<td>{f'{r.normalized_score:.1f}' if r.normalized_score is not None else '-'}</td>"
        f"<td>{f'[{r.normalized_ci95[0]:.1f}, {r.normalized_ci95[1]:.1f}]' if r.normalized_ci95 else '-'}</td>"
        f"<td>{r.episodes}</td></tr>" for r in records)
    return ("<h2>evaluations</h2><table id=version-evals><tr><th>composition</th><th>env</th>"
            f"<th>D4RL-normalised</th><th>95 % interval</th><th>episodes</th></tr>{rows}</table>")


def _vn(n: int | None) -> str:
    return f"v{n}" if n else "-"


def _frozen_note(x: LineageEntry) -> str:
    return " <b>(frozen)</b>" if x.attrs.get("frozen") else ""


def _curve_svg(v: ArtifactVersion) -> str | None:
    try:
        fig = plots.curve_figure(v.manifest, v.ref)
    except ModhubError:
        return None
    return plots.to_svg(fig) if fig is not None else None


def lineage_svg(nodes: dict[str, ArtifactVersion | None], edges: Sequence[LineageEntry], focus: str | None) -> str:
    """The lineage graph as a layered SVG drawing.

    One column per kind, one box per version, an arrow parent -> child per edge (dashed and
    labelled for frozen guidance, the GFDT edge).
    """
    columns: dict[str, list[str]] = {k: [] for k in LAYERS}
    for ref in sorted(nodes):
        kind = ref.split("/", 1)[0]
        columns.setdefault(kind, []).append(ref)
    box_w, box_h, col_gap, row_gap, pad = 240, 34, 90, 40, 20
    pos: dict[str, tuple[int, int]] = {}
    used = [k for k in columns if columns[k]]
    for ci, kind in enumerate(used):
        for ri, ref in enumerate(columns[kind]):
            pos[ref] = (pad + ci * (box_w + col_gap), pad + 54 + ri * (box_h + row_gap))
    width = pad * 2 + max(len(used), 1) * (box_w + col_gap) - col_gap
    height = pad * 2 + 54 + max((len(c) for c in columns.values()), default=1) * (box_h + row_gap)
    out = [f'<svg id=lineage-graph xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="11">',
           '<defs><marker id="arrow" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="7" markerHeight="7" '
           'orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" fill="#546e7a"/></marker></defs>']
    for ci, kind in enumerate(used):
        out.append(f'<text x="{pad + ci * (box_w + col_gap)}" y="{pad + 10}" font-weight="bold" fill="#455a64">'
                   f'{e(kind)}</text>')
    for edge in edges:
        if edge.parent_ref not in pos or edge.child_ref not in pos:
            continue
        (px, py), (cx, cy) = pos[edge.parent_ref], pos[edge.child_ref]
        y1: float  # box rows are whole pixels; a box's middle is a half
        y2: float
        ly: float
        if abs(cx - px) > box_w + col_gap:  # jumps over a column: arc above the boxes, not behind them
            x1, y1, x2, y2 = px + box_w * 0.75, py, cx + box_w * 0.25, cy
            lift = min(py, cy) - 26
            path = f"M{x1},{y1} C{x1},{lift} {x2},{lift} {x2},{y2}"
            lx, ly = (x1 + x2) / 2, lift + 16
        else:
            x1, y1, x2, y2 = px + box_w, py + box_h / 2, cx, cy + box_h / 2
            if x2 <= x1:  # same column or backwards: go round the left side
                x1, x2 = px, cx
            path = f"M{x1},{y1} C{(x1 + x2) / 2},{y1} {(x1 + x2) / 2},{y2} {x2},{y2}"
            lx, ly = (x1 + x2) / 2, (y1 + y2) / 2 - 4
        frozen = bool(edge.attrs.get("frozen"))
        style = 'stroke="#1565c0" stroke-width="2" stroke-dasharray="6 4"' if frozen else \
            'stroke="#546e7a" stroke-width="1.4"'
        label = edge.relation + (" (frozen)" if frozen else "")
        out.append(f'<g class="edge{" frozen" if frozen else ""}" data-parent="{e(edge.parent_ref)}" '
                   f'data-child="{e(edge.child_ref)}" data-relation="{e(edge.relation)}">'
                   f'<title>{e(edge.parent_ref)} → {e(edge.child_ref)}: {e(label)}</title>'
                   f'<path d="{path}" fill="none" {style} marker-end="url(#arrow)"/>'
                   f'<text x="{lx}" y="{ly}" text-anchor="middle" '
                   f'fill="{"#1565c0" if frozen else "#78909c"}" font-size="9">{e(label)}</text></g>')
    for ref, (x, y) in pos.items():
        v = nodes[ref]
        deleted = v is not None and v.status != "ready"
        fill = "#fff3e0" if ref == focus else ("#eeeeee" if deleted or v is None else "#ffffff")
        out.append(f'<a href="/v?{e(q(ref=ref))}"><g class="node" data-ref="{e(ref)}"><rect x="{x}" y="{y}" '
                   f'width="{box_w}" height="{box_h}" rx="5" fill="{fill}" stroke="#90a4ae"/>'
                   f'<title>{e(ref)}</title><text x="{x + 8}" y="{y + 21}" fill="#263238">{e(_short(ref))}</text>'
                   '</g></a>')
    out.append("</svg>")
    return "".join(out)


def _short(ref: str, n: int = 38) -> str:
    name = ref.split("/", 1)[1]
    return name if len(name) <= n else name[: n - 8] + "…" + name[-7:]


def lineage_page(server: Server, request: Request) -> HTMLResponse:
    from modhub.server.api import ref_param

    reg = server.registry
    ref = ref_param(request, required=False)
    if ref is not None:
        root = reg.resolve(ref, include_deleted=True)
        edges = reg.lineage(root.ref, direction="both")
        focus: str | None = root.ref
        title = f"lineage of {root.ref}"
    else:
        live = reg.ls()[:MAX_GRAPH_NODES]
        seen: dict[tuple[str, str], LineageEntry] = {}
        for v in live:
            for x in reg.lineage(v.ref, direction="up", max_depth=1):
                seen[(x.child_ref, x.parent_ref + x.relation)] = x
        edges, focus, title = list(seen.values()), None, "lineage"
    nodes: dict[str, ArtifactVersion | None] = {}
    if ref is not None:
        nodes[root.ref] = root
    for x in edges:
        for r in (x.parent_ref, x.child_ref):
            if r not in nodes and len(nodes) < MAX_GRAPH_NODES:
                try:
                    nodes[r] = reg.resolve(r, include_deleted=True)
                except ModhubError:
                    nodes[r] = None
    if ref is None:
        for v in reg.ls()[:MAX_GRAPH_NODES]:
            nodes.setdefault(v.ref, v)
    legend = ("<p class=muted>arrows go from what was used to what was made; <span style='color:#1565c0'>dashed blue"
              "</span>: frozen guidance (GFDT). Click a box for its version page.</p>")
    listing = "<ul>" + "".join(f"<li class=edge-item>{vlink(x.parent_ref)} → {vlink(x.child_ref)} "
                               f"({e(x.relation)}{', frozen' if x.attrs.get('frozen') else ''})</li>"
                               for x in edges) + "</ul>"
    body = legend + f"<div class=figure>{lineage_svg(nodes, edges, focus)}</div>" + \
        (listing if edges else "<p class=muted>no lineage edges</p>")
    return page(title, body)


def _cell_title(rec: Any) -> str:
    parts = [f"{rec.report.verdict.value}: {rec.report.guidance_ref} × {rec.report.diffusion_ref}"]
    for c in rec.report.checks:
        val = f"{c.value:.4g}" if isinstance(c.value, float) else (c.value if c.value is not None else "")
        parts.append(f"{c.name} {c.status.value} {val}" + (f" (threshold {c.threshold})" if c.threshold else ""))
    return "\n".join(parts)


def compat_page(server: Server, request: Request) -> HTMLResponse:
    matrix, cells = server.hub.compat_stored_matrix()
    if not matrix.guidance:
        return page("compatibility matrix", "<p class=muted>no stored compatibility reports yet (`modhub compat "
                                            "matrix` computes them)</p>")
    head = "".join(f"<th>{vlink(d)}</th>" for d in matrix.diffusion)
    rows = []
    for g in matrix.guidance:
        tds = []
        for d in matrix.diffusion:
            rec = cells.get((g, d))
            if rec is None:
                tds.append("<td class='cell none'>-</td>")
                continue
            verdict = rec.report.verdict.value
            tds.append(f"<td class='cell {verdict}' title='{e(_cell_title(rec))}' data-guidance='{e(g)}' "
                       f"data-diffusion='{e(d)}'><a href='/compat/report?{e(q(guidance=g, diffusion=d))}'>"
                       f"{verdict}</a></td>")
        rows.append(f"<tr><th>{vlink(g)}</th>{''.join(tds)}</tr>")
    body = ("<p class=muted>rows: guidance; columns: what it was checked against. Hover a cell for the distances, "
            "click it for the report.</p>"
            f"<table id=matrix><tr><th>guidance \\ diffusion</th>{head}</tr>{''.join(rows)}</table>")
    return page("compatibility matrix", body)


def compat_report_page(server: Server, request: Request) -> HTMLResponse:
    from modhub.server.api import ref_param

    g, d = ref_param(request, "guidance"), ref_param(request, "diffusion")
    assert g is not None and d is not None
    _, cells = server.hub.compat_stored_matrix()
    gv, dv = server.registry.resolve(g, include_deleted=True), server.registry.resolve(d, include_deleted=True)
    rec = cells.get((gv.ref, dv.ref))
    if rec is None:
        return page("compatibility report", f"<p>no stored report for {vlink(gv.ref)} × {vlink(dv.ref)}</p>")
    r = rec.report
    rows = "".join(f"<tr><td>{e(c.name)}</td><td class='cell {c.status.value}'>{c.status.value}</td>"
                   f"<td>{e(c.value if c.value is not None else '')}</td><td>{e(c.threshold or '')}</td>"
                   f"<td>{e(c.reason)}</td></tr>" for c in r.checks)
    body = (f"<p>{vlink(r.guidance_ref)} × {vlink(r.diffusion_ref)}: <span class='cell {r.verdict.value}' "
            f"style='padding:.2em .6em'>{r.verdict.value}</span> (checker {e(r.checker_version)}, stored "
            f"{rec.created_at:%Y-%m-%d %H:%M} UTC)</p><table id=checks><tr><th>check</th><th>status</th><th>value</th>"
            f"<th>threshold</th><th>reason</th></tr>{rows}</table>")
    return page("compatibility report", body)


def evals_page(server: Server, request: Request) -> HTMLResponse:
    records = server.hub.eval_ls()
    if not records:
        return page("evaluations", "<p class=muted>no stored evaluations yet (`modhub eval` stores them)</p>")
    points: dict[tuple[str, float | None], str] = {(p.label, p.mean): p.group
                                                   for p in server.hub.score_points(records)}
    rows = []
    for r in records:
        score = r.normalized_score
        ci = r.normalized_ci95
        label = r.policy_ref or r.parts
        rows.append(
            f"<tr><td>{e(label)}</td><td>{e(points.get((label, score), '-'))}</td><td>{e(r.env_id)}</td>"
            f"<td data-v='{score if score is not None else ''}'>{f'{score:.1f}' if score is not None else '-'}</td>"
            f"<td>{f'[{ci[0]:.1f}, {ci[1]:.1f}]' if ci else '-'}</td><td data-v='{r.return_mean}'>{r.return_mean:.1f}"
            f"</td><td data-v='{r.episodes}'>{r.episodes}</td><td>{e(', '.join(str(s) for s in r.seeds[:3]))}"
            f"{'…' if len(r.seeds) > 3 else ''}</td></tr>")
    table = ("<table class=sortable id=evals><thead><tr><th>composition</th><th>dataset / mode</th><th>env</th>"
             "<th>score</th><th>95 % CI</th><th>return</th><th>episodes</th><th>seeds</th></tr></thead>"
             f"<tbody>{''.join(rows)}</tbody></table>")
    fig = ""
    pts = server.hub.score_points(records)
    if pts:
        try:
            fig = f"<div class=figure>{plots.to_svg(plots.scores_figure(pts))}</div>"
        except ModhubError:
            fig = ""
    return page("evaluations", "<p class=muted>click a column header to sort</p>" + table + fig)


def curves_page(server: Server, request: Request) -> HTMLResponse:
    from modhub.server.api import ref_param

    ref = ref_param(request, required=False)
    reg = server.registry
    if ref is not None:
        v = reg.resolve(ref)
        fig = _curve_svg(v)
        return page(f"learning curves of {v.ref}", f"<div class=figure>{fig}</div>" if fig else
                    "<p class=muted>this version recorded no learning curve</p>")
    with_curves = [v for v in [*reg.ls("guidance"), *reg.ls("diffusion")] if plots.curve_series(v.manifest)]
    items = "".join(f"<li><a href='/curves?{e(q(ref=v.ref))}'>{e(v.ref)}</a></li>" for v in with_curves)
    return page("learning curves", f"<ul>{items}</ul>" if items else
                "<p class=muted>no version recorded a learning curve (training writes one)</p>")


# ---------------------------------------------------------------------------------------------- login


def login_page(server: Server, request: Request, message: str = "") -> HTMLResponse:
    note = f"<p style='color:#c62828'>{e(message)}</p>" if message else ""
    return page("log in", f"{note}<form method=post action=/login><label>token <input type=password name=token "
                          "size=50 autocomplete=off></label> <button type=submit>log in</button></form>"
                          "<p class=muted>a token from `modhub token create` (read scope is enough to browse)</p>")


async def login_post(request: Request) -> Response:
    from modhub.server.api import COOKIE

    server: Server = request.app.state.server
    raw = b""
    async for chunk in request.stream():  # a login form is a few hundred bytes: read at most 4 KiB
        raw += chunk
        if len(raw) > 4096:
            return login_page(server, request, "login form too large")
    form = raw.decode("utf-8", "replace")
    token = urllib.parse.parse_qs(form).get("token", [""])[0].strip()
    info = await run_in_threadpool(server.tokens.authenticate, token)
    if info is None:
        return login_page(server, request, "unknown or revoked token")
    resp = RedirectResponse("/", status_code=303)
    resp.set_cookie(COOKIE, token, httponly=True, samesite="strict", secure=request.url.scheme == "https")
    return resp


def logout(request: Request) -> Response:
    from modhub.server.api import COOKIE

    resp = RedirectResponse("/login", status_code=303)
    resp.delete_cookie(COOKIE)
    return resp


def _html(server: Server, fn: Callable[[Server, Request], HTMLResponse]) -> Callable[[Request], Any]:
    async def endpoint(request: Request) -> Response:
        def work() -> Response:
            try:
                server.caller(request, "read")
            except (AuthRequired, PermissionDenied):
                return RedirectResponse("/login", status_code=303)
            try:
                return fn(server, request)
            except ModhubError as exc:
                from modhub.server.wire import status_of

                resp = page(type(exc).__name__, f"<p>{e(exc)}</p>")
                resp.status_code = status_of(exc)
                return resp

        return await run_in_threadpool(work)

    return endpoint


def web_routes(server: Server) -> list[Route]:
    async def login_get(request: Request) -> Response:
        return login_page(server, request)

    return [
        Route("/", _html(server, artifacts_page)),
        Route("/v", _html(server, version_page)),
        Route("/lineage", _html(server, lineage_page)),
        Route("/compat", _html(server, compat_page)),
        Route("/compat/report", _html(server, compat_report_page)),
        Route("/evals", _html(server, evals_page)),
        Route("/curves", _html(server, curves_page)),
        Route("/login", login_get, methods=["GET"]),
        Route("/login", login_post, methods=["POST"]),
        Route("/logout", logout),
    ]
