"""Composer commands: compose, compat (show / matrix / ls), eval, report.

``compat`` is a plain typer group, so a report is ``modhub compat show G D``. The bare form
``modhub compat G D`` is gone: routing an unknown sub-command to ``show`` took overriding click's
argument parsing, which typer offers no public API for, and that kind of internals use has broken
other CLIs on typer upgrades.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from rich.table import Table

from modhub.cli.app import Home, Json, command, console, emit_json, group, hub
from modhub.errors import ConfigError

_STYLE = {"PASS": "green", "WARN": "yellow", "FAIL": "red", "SKIP": "dim"}


compat_app = group("compat", "Compatibility reports: can this guidance steer this diffusion model?")

Mode = Literal["gradient", "select", "both", "native"]
GuidanceOpt = Annotated[str, typer.Option("--guidance", "-g", metavar="REF", help="The guidance module.")]
DiffusionOpt = Annotated[str, typer.Option("--diffusion", "-d", metavar="REF", help="The diffusion model.")]
ModeOpt = Annotated[Mode, typer.Option("--mode", help="gradient: shift every denoising step by λ∇Q/‖∇Q‖; "
                                       "select: one of N candidates by Q (see --selection); both; native: the "
                                       "diffusion model's own rule (its candidates, selection and temperature; "
                                       "for a bc model, its recipe's guided rule: GAI; --lambda, --candidates, "
                                       "--selection and --temperature are not used).")]
LamOpt = Annotated[float, typer.Option("--lambda", min=0.0, help="λ: the most one denoising step moves an action.")]
CandOpt = Annotated[int, typer.Option("--candidates", min=1, help="Candidates per state for selection.")]
SelectionOpt = Annotated[Literal["argmax", "softmax"] | None, typer.Option(
    "--selection", show_default=False,
    help="For select/both. softmax (default): one candidate drawn with probability ∝ exp(Q/T), DQL's and EDP's "
         "rule; argmax: the highest Q, IDQL's. Greedy picks find a critic's errors: bench/results/swap-rollouts.md.")]
TempOpt = Annotated[float | None, typer.Option("--temperature", show_default=False,
                                               help="T of --selection softmax, above 0 (default 1).")]
Guidance2Opt = Annotated[str | None, typer.Option("--guidance2", metavar="REF",
                                                  help="A second guidance (double guidance).")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Compose even when the verdict is FAIL (recorded as forced).")]


def _settings(h: Any, diffusion: str, mode: str, lam: float, candidates: int, selection: str | None = None,
              temperature: float | None = None) -> Any:
    """The compose settings the options ask for; ``native`` reads the diffusion model's own rule.

    --selection and --temperature are refused where nothing is selected, so that a softmax asked for
    is never silently a gradient shift.
    """
    from modhub.compose.settings import ComposeSettings

    asked = [o for o, v in (("--selection", selection), ("--temperature", temperature)) if v is not None]
    if asked and mode not in ("select", "both"):
        raise ConfigError(f"{' and '.join(asked)}: for choosing among candidates, so with --mode select or both, "
                          f"not --mode {mode}")
    if mode == "native":
        return h.native_settings(diffusion)
    if temperature is not None and temperature <= 0:
        raise ConfigError(f"--temperature must be above 0 (softmax over Q/T), got {temperature:g}")
    return ComposeSettings(mode=mode, lam=lam, candidates=candidates, selection=selection or "softmax",
                           temperature=1.0 if temperature is None else temperature)


def _verdict(v: str) -> str:
    return f"[{_STYLE.get(v, 'bold')}]{v}[/]"


def _print_report(report: Any) -> None:
    console.print(f"{_verdict(report.verdict.value)}  {report.guidance_ref} guiding {report.diffusion_ref}")
    table = Table(box=None, pad_edge=False)
    for col in ("check", "status", "value", "threshold", "reason"):
        table.add_column(col, no_wrap=col in ("check", "status"))
    for c in report.checks:
        value = f"{c.value:.4g}" if isinstance(c.value, float) else ("-" if c.value is None else str(c.value))
        table.add_row(c.name, _verdict(c.status.value), value, c.threshold or "-", c.reason)
    console.print(table)
    for note in report.notes:
        console.print(f"note: {note}", markup=False)


# ---------------------------------------------------------------------------------------------- compose
@command(name="compose")
def compose_cmd(
    guidance: GuidanceOpt,
    diffusion: DiffusionOpt,
    mode: ModeOpt = "gradient",
    lam: LamOpt = 0.05,
    candidates: CandOpt = 16,
    selection: SelectionOpt = None,
    temperature: TempOpt = None,
    guidance2: Guidance2Opt = None,
    force: ForceOpt = False,
    name: Annotated[str | None, typer.Option("--name", help="Policy name (default DIFFUSION-with-GUIDANCE).")] = None,
    alias: Annotated[str | None, typer.Option("--alias", help="Point this alias at the policy.")] = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Check a guidance against a diffusion model and register the composition as a policy artifact.

    A FAIL verdict refuses (exit 7) unless --force. The last line is the policy's ref.
    """
    with hub(home) as h:
        v = h.compose(guidance, diffusion, settings=_settings(h, diffusion, mode, lam, candidates, selection,
                                                             temperature),
                      guidance2=guidance2, force=force, name=name, alias=alias)
        rec = h.composition_of(v)
    if as_json:
        emit_json({"ref": v.ref, "sha256": v.sha256, "existed": v.existed, "verdict": rec["verdict"],
                   "forced": rec["forced"], "settings": rec["settings"], "reports": rec["reports"]})
        return
    for r in rec["reports"]:
        bad = [c for c in r["checks"] if c["status"] in ("WARN", "FAIL")]
        console.print(f"{_verdict(r['verdict'])}  {r['guidance_ref']} guiding {r['diffusion_ref']}")
        for c in bad:
            console.print(f"  {c['name']}: {c['reason']}", markup=False)
    if rec["forced"]:
        console.print("[red]forced[/]: composed despite the FAIL verdict (recorded in the policy as forced: true)")
    if v.existed:
        console.print(f"identical composition already stored as {v.ref}")
    print(v.ref)


# ---------------------------------------------------------------------------------------------- compat
@command(compat_app, name="show")
def compat_show(
    guidance: Annotated[str, typer.Argument(metavar="G", help="Guidance ref.")],
    diffusion: Annotated[str, typer.Argument(metavar="D", help="Diffusion model ref (or a dataset ref).")],
    mode: ModeOpt = "gradient",
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Show the compatibility report of guidance G with diffusion model D (computed once, then stored)."""
    with hub(home) as h:
        rec = h.compat_record(guidance, diffusion, settings=_settings(h, diffusion, mode, 0.05, 16))
    if as_json:
        emit_json(rec.to_json())
        return
    _print_report(rec.report)
    how = "computed now and stored" if rec.computed else "stored report"
    console.print(f"{how} ({rec.created_at:%Y-%m-%d %H:%M} UTC, {rec.report.checker_version}, "
                  f"{rec.report.calibration})", markup=False)


@command(compat_app, name="matrix")
def compat_matrix(
    guidance: Annotated[str | None, typer.Option("--guidance", metavar="PATTERN",
                                                 help="Glob on guidance names (or name:vN, kind/name:vN).")] = None,
    diffusion: Annotated[str | None, typer.Option("--diffusion", metavar="PATTERN",
                                                  help="Glob on diffusion names (or name:vN, kind/name:vN).")] = None,
    all_versions: Annotated[bool, typer.Option("--all-versions", help="Every live version, not only the newest "
                                               "of each name.")] = False,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """The guidance x diffusion table of verdicts (missing reports are computed and stored)."""
    with hub(home) as h:
        m = h.compat_matrix(guidance, diffusion, all_versions=all_versions,
                            progress=not as_json and sys.stderr.isatty())
    if as_json:
        emit_json(m.to_json())
        return
    if not m.guidance or not m.diffusion:
        console.print("no guidance x diffusion pairs match")
        return
    table = Table(box=None, pad_edge=False)
    table.add_column("guidance \\ diffusion", no_wrap=True)
    for d in m.diffusion:
        table.add_column(d, no_wrap=True)
    for g in m.guidance:
        table.add_row(g, *(_verdict(m.verdicts[g][d]) for d in m.diffusion))
    console.print(table)


@command(compat_app, name="ls")
def compat_ls(
    verdict: Annotated[str | None, typer.Option("--verdict", metavar="pass|warn|fail",
                                                help="Only reports with this verdict.")] = None,
    as_json: Json = False,
    home: Home = None,
) -> None:
    """List stored compatibility reports."""
    with hub(home) as h:
        recs = h.compat_ls(verdict)
    if as_json:
        emit_json([r.to_json() for r in recs])
        return
    if not recs:
        console.print("no stored reports match")
        return
    table = Table(box=None, pad_edge=False)
    for col in ("guidance", "diffusion", "needs", "verdict", "stored (UTC)", "why"):
        table.add_column(col, no_wrap=col != "why")
    for r in recs:
        worst = r.report.verdict.value
        bad = [c.reason for c in r.report.checks if c.status.value == worst and worst != "PASS"]
        table.add_row(r.report.guidance_ref, r.report.diffusion_ref, ",".join(r.requires) or "-",
                      _verdict(r.report.verdict.value), f"{r.created_at:%Y-%m-%d %H:%M}", "; ".join(bad) or "-")
    console.print(table)


# ---------------------------------------------------------------------------------------------- eval
@command(name="eval")
def eval_cmd(
    ref: Annotated[str | None, typer.Argument(metavar="REF", help="A policy, or a diffusion model (with its own "
                                              "guidance); or give --guidance and --diffusion.",
                                              show_default=False)] = None,
    guidance: Annotated[str | None, typer.Option("--guidance", "-g", metavar="REF",
                                                 help="Guidance of a pair composed on the fly.")] = None,
    diffusion: Annotated[str | None, typer.Option("--diffusion", "-d", metavar="REF",
                                                  help="Diffusion model of a pair composed on the fly.")] = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes (episode i from seed SEED+i).")] = 10,
    seed: Annotated[int, typer.Option("--seed", min=0, help="First episode seed (also seeds the policy).")] = 0,
    envs: Annotated[int, typer.Option("--envs", min=1, help="Vectorised environments.")] = 8,
    video: Annotated[Path | None, typer.Option("--video", metavar="OUT.gif", help="Record one episode as a GIF.")]
    = None,
    rerun: Annotated[bool, typer.Option("--rerun", help="Roll out again even if this evaluation is stored.")] = False,
    mode: ModeOpt = "gradient",
    lam: LamOpt = 0.05,
    candidates: CandOpt = 16,
    selection: SelectionOpt = None,
    temperature: TempOpt = None,
    guidance2: Guidance2Opt = None,
    force: ForceOpt = False,
    device: Annotated[str, typer.Option("--device", help="Where the networks run: auto (CUDA if torch sees a GPU), "
                                        "cpu, cuda or cuda:N; the policy's noise is drawn on the CPU.")] = "auto",
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Roll a composition out in its real environment and store its score.

    D4RL-normalised score, std and 95% CI, stored keyed by the resolved composition, environment
    version and seeds (reused unless --rerun).
    """
    pair = guidance is not None or diffusion is not None
    if pair == (ref is not None) or (pair and (guidance is None or diffusion is None)):
        raise ConfigError("eval takes either REF, or both --guidance G and --diffusion D")
    target: Any = (guidance, diffusion) if pair else ref
    with hub(home) as h:
        rec = h.evaluate(target, episodes=episodes, seed=seed, num_envs=envs, video=video, rerun=rerun,
                         guidance2=guidance2 if pair else None,
                         settings=_settings(h, str(diffusion), mode, lam, candidates, selection, temperature)
                         if pair else None,
                         force=force,
                         progress=not as_json and sys.stdout.isatty(), device=device)
    if as_json:
        emit_json(rec.to_json())
        return
    console.print(rec.summary(), markup=False)
    console.print(f"  {rec.parts}  seeds {rec.seeds[0]}..{rec.seeds[-1]}  {rec.env_id} "
                  f"(gymnasium {rec.result.env.gymnasium_version}, mujoco {rec.result.env.mujoco_version})",
                  markup=False)
    if rec.video is not None:
        console.print(f"  video {rec.video.path} ({rec.video.frames} frames)", markup=False)


# ---------------------------------------------------------------------------------------------- report
@command(name="report")
def report_cmd(
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNG figures (created if needed).")],
    as_json: Json = False,
    home: Home = None,
) -> None:
    """Draw learning curves (one panel per quantity), scores with 95 % intervals and the compat matrix as PNG."""
    with hub(home) as h:
        rep = h.report(out)
    if as_json:
        emit_json(rep.to_json())
        return
    console.print(f"{rep.curves} learning-curve figure(s), {rep.scores} stored score(s)")
    for f in rep.files:
        print(f)
