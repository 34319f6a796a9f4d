"""Stored answers: compatibility reports and evaluation results.

Tables ``compat_reports`` and ``eval_results``, revision 0003.

Both follow one rule, "the same question is never computed twice": a question is a key built
from resolved content (sha256s, never refs, which move), and :meth:`ResultStore.compat` /
:meth:`ResultStore.evaluation` return the stored answer when there is one, and otherwise run the
caller's ``compute`` *outside* any transaction (an evaluation takes minutes; a write lock must
not) and store its answer in one short write. Two processes asking the same new question at once
may both compute; the UNIQUE key keeps exactly one answer, the first one written, and both
callers get that one.

The registry stores and resolves; it does not know what a compatibility report contains (that
is :mod:`modhub.compose`, a sibling layer): reports are stored as JSON with their verdict.
Evaluation results are :class:`modhub.eval.EvalResult` records (a lower layer).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from modhub.config import canonical_digest, canonical_json
from modhub.errors import ConfigError
from modhub.eval.evaluate import EvalResult
from modhub.registry.db import Database
from modhub.registry.entities import _Frozen
from modhub.registry.models import CompatReportRow, EvalResultRow, aware, utcnow
from modhub.registry.store import Registry

VERDICTS: tuple[str, ...] = ("PASS", "WARN", "FAIL")


def _sha(value: str | None, what: str, *, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str) or len(value) != 64 or any(c not in "0123456789abcdef" for c in value):
        raise ConfigError(f"{what} must be a full sha256 (64 lowercase hex), got {value!r}")
    return value


# ---------------------------------------------------------------------------------------------- compat
class CompatQuestion(_Frozen):
    """Which report: the bytes on both sides, the checker version and the required capabilities.

    The bytes are the guidance's and the diffusion model's (or dataset's); the capabilities are those the
    strategy requires of this guidance (the only part of the settings a report depends on). The refs are for
    display only.
    """

    guidance_sha256: str
    diffusion_sha256: str
    checker_version: str
    requires: tuple[str, ...]
    guidance_ref: str
    diffusion_ref: str

    @property
    def requires_key(self) -> str:
        return ",".join(sorted(set(self.requires)))


class StoredCompat(_Frozen):
    """A stored report. ``computed`` is True only for the call that computed and stored it."""

    id: int
    guidance_sha256: str
    diffusion_sha256: str
    checker_version: str
    requires: tuple[str, ...]
    verdict: str
    guidance_ref: str
    diffusion_ref: str
    report: dict[str, Any]
    created_at: datetime
    computed: bool = False


def _compat_entity(row: CompatReportRow, *, computed: bool = False) -> StoredCompat:
    return StoredCompat(
        id=row.id, guidance_sha256=row.guidance_sha256, diffusion_sha256=row.diffusion_sha256,
        checker_version=row.checker_version, requires=tuple(x for x in row.requires.split(",") if x),
        verdict=row.verdict, guidance_ref=row.guidance_ref, diffusion_ref=row.diffusion_ref,
        report=json.loads(row.report_json), created_at=aware(row.created_at), computed=computed,
    )


# ---------------------------------------------------------------------------------------------- eval
class EvalQuestion(_Frozen):
    """Which evaluation: the resolved composition and how it was rolled out.

    ``composition_key`` is the digest of the behavioural identity of the policy (the sha256 of the
    diffusion model and of each guidance, in slot order, plus the inference config actually used),
    so a ``policy`` artifact and the same pair composed on the fly share their results, while
    ``idql:v2 + dql:v1`` and ``idql:v3 + dql:v1`` never do. ``env_digest`` covers the environment
    record (id, kwargs, gymnasium and MuJoCo versions, spaces).
    """

    composition_key: str
    composition: dict[str, Any]
    settings_digest: str
    diffusion_sha256: str
    diffusion_ref: str
    guidance_sha256: str | None = None
    guidance_ref: str | None = None
    guidance2_sha256: str | None = None
    guidance2_ref: str | None = None
    policy_sha256: str | None = None
    policy_ref: str | None = None
    env_id: str
    env_version: str | None
    env_digest: str
    seed: int
    episodes: int
    num_envs: int

    @property
    def eval_key(self) -> str:
        return canonical_digest({"composition": self.composition_key, "env_id": self.env_id, "env": self.env_digest,
                                 "seed": self.seed, "episodes": self.episodes, "num_envs": self.num_envs})


class StoredEval(_Frozen):
    """A stored evaluation: the question's key fields, the scores, and the full :class:`EvalResult`."""

    id: int
    eval_key: str
    composition_key: str
    composition: dict[str, Any]
    settings_digest: str
    policy_ref: str | None
    policy_sha256: str | None
    diffusion_ref: str
    diffusion_sha256: str
    guidance_ref: str | None
    guidance_sha256: str | None
    guidance2_ref: str | None
    guidance2_sha256: str | None
    env_id: str
    env_version: str | None
    env_digest: str
    seed: int
    seeds: tuple[int, ...]
    episodes: int
    num_envs: int
    normalized_mean: float | None
    normalized_std: float | None
    normalized_ci95: tuple[float, float] | None
    return_mean: float
    return_std: float
    returns: tuple[float, ...]
    result: EvalResult
    created_at: datetime
    computed: bool = False


def _eval_entity(row: EvalResultRow, *, computed: bool = False) -> StoredEval:
    ci = (None if row.normalized_ci_low is None or row.normalized_ci_high is None
          else (row.normalized_ci_low, row.normalized_ci_high))
    return StoredEval(
        id=row.id, eval_key=row.eval_key, composition_key=row.composition_key,
        composition=json.loads(row.composition_json), settings_digest=row.settings_digest,
        policy_ref=row.policy_ref, policy_sha256=row.policy_sha256, diffusion_ref=row.diffusion_ref,
        diffusion_sha256=row.diffusion_sha256, guidance_ref=row.guidance_ref, guidance_sha256=row.guidance_sha256,
        guidance2_ref=row.guidance2_ref, guidance2_sha256=row.guidance2_sha256, env_id=row.env_id,
        env_version=row.env_version, env_digest=row.env_digest, seed=row.seed,
        seeds=tuple(json.loads(row.seeds_json)), episodes=row.episodes, num_envs=row.num_envs,
        normalized_mean=row.normalized_mean, normalized_std=row.normalized_std, normalized_ci95=ci,
        return_mean=row.return_mean, return_std=row.return_std, returns=tuple(json.loads(row.returns_json)),
        result=EvalResult.model_validate_json(row.result_json), created_at=aware(row.created_at), computed=computed,
    )


def _fill_eval(row: EvalResultRow, q: EvalQuestion, r: EvalResult) -> None:
    """Write the answer's columns (insert, or replace on a rerun)."""
    if r.episodes != q.episodes or r.seed != q.seed or r.env.env_id != q.env_id:
        raise ConfigError(f"evaluation result ({r.env.env_id}, seed {r.seed}, {r.episodes} episodes) does not "
                          f"answer the question asked ({q.env_id}, seed {q.seed}, {q.episodes} episodes)")
    ci = r.normalized_ci95
    row.seeds_json = canonical_json(list(r.seeds))
    row.normalized_mean = r.normalized_score
    row.normalized_std = r.normalized_std
    row.normalized_ci_low = ci[0] if ci is not None else None
    row.normalized_ci_high = ci[1] if ci is not None else None
    row.return_mean = r.return_mean
    row.return_std = r.return_std
    row.returns_json = canonical_json(list(r.returns))
    row.result_json = r.model_dump_json()
    row.created_at = utcnow()


# ---------------------------------------------------------------------------------------------- store
class ResultStore:
    """Get-or-compute access to stored reports and evaluations of one registry.

    The get-or-compute rule (:meth:`compat`, :meth:`evaluation`) is written once, over six
    primitives: ``get_compat`` / ``put_compat`` / ``list_compat`` and ``get_eval`` / ``put_eval`` /
    ``list_eval``. A hub server's client (:mod:`modhub.server.client`) overrides only those, so a
    remote hub computes a missing answer locally and stores it on the server.
    """

    def __init__(self, registry: Registry | None) -> None:
        self.registry = registry

    @property
    def _db(self) -> Database:
        assert self.registry is not None, "a ResultStore without a registry must override the primitives"
        return self.registry.db

    # ---------------------------------------------------------------- compat

    @staticmethod
    def _compat_row(s: Session, q: CompatQuestion) -> CompatReportRow | None:
        row = CompatReportRow
        return s.scalar(select(row).where(
            row.guidance_sha256 == q.guidance_sha256, row.diffusion_sha256 == q.diffusion_sha256,
            row.checker_version == q.checker_version, row.requires == q.requires_key))

    def get_compat(self, q: CompatQuestion) -> StoredCompat | None:
        """The stored report for this question, or None."""
        with self._db.read() as s:
            row = self._compat_row(s, q)
            return _compat_entity(row) if row is not None else None

    def compat(self, q: CompatQuestion, compute: Callable[[], Mapping[str, Any]]) -> StoredCompat:
        """The stored report, or ``compute()`` (a report as JSON with a ``verdict``) stored and returned."""
        _sha(q.guidance_sha256, "guidance sha256")
        _sha(q.diffusion_sha256, "diffusion sha256")
        found = self.get_compat(q)
        if found is not None:
            return found
        return self.put_compat(q, compute())

    def put_compat(self, q: CompatQuestion, answer: Mapping[str, Any]) -> StoredCompat:
        """Store the answer to ``q`` unless one is stored already (the first answer written wins)."""
        _sha(q.guidance_sha256, "guidance sha256")
        _sha(q.diffusion_sha256, "diffusion sha256")
        report = dict(answer)
        verdict = report.get("verdict")
        if verdict not in VERDICTS:
            raise ConfigError(f"a compatibility report needs a verdict in {VERDICTS}, got {verdict!r}")
        text = canonical_json(report)

        def txn(s: Session) -> StoredCompat:
            row = self._compat_row(s, q)
            if row is not None:  # another process answered first: keep its answer
                return _compat_entity(row)
            row = CompatReportRow(guidance_sha256=q.guidance_sha256, diffusion_sha256=q.diffusion_sha256,
                                  checker_version=q.checker_version, requires=q.requires_key, verdict=verdict,
                                  guidance_ref=q.guidance_ref, diffusion_ref=q.diffusion_ref, report_json=text,
                                  created_at=utcnow())
            s.add(row)
            s.flush()
            return _compat_entity(row, computed=True)

        return self._db.write(txn)

    def list_compat(self, *, verdict: str | None = None, guidance_sha256: str | None = None,
                    diffusion_sha256: str | None = None, checker_version: str | None = None) -> list[StoredCompat]:
        """Stored reports matching every given filter, oldest first."""
        q = select(CompatReportRow)
        if verdict is not None:
            v = verdict.upper()
            if v not in VERDICTS:
                raise ConfigError(f"verdict must be one of pass, warn, fail; got {verdict!r}")
            q = q.where(CompatReportRow.verdict == v)
        for col, val in ((CompatReportRow.guidance_sha256, guidance_sha256),
                         (CompatReportRow.diffusion_sha256, diffusion_sha256),
                         (CompatReportRow.checker_version, checker_version)):
            if val is not None:
                q = q.where(col == val)
        with self._db.read() as s:
            return [_compat_entity(r) for r in s.scalars(q.order_by(CompatReportRow.created_at, CompatReportRow.id))]

    # ---------------------------------------------------------------- evaluations

    def get_eval(self, q: EvalQuestion) -> StoredEval | None:
        with self._db.read() as s:
            row = s.scalar(select(EvalResultRow).where(EvalResultRow.eval_key == q.eval_key))
            return _eval_entity(row) if row is not None else None

    def evaluation(self, q: EvalQuestion, compute: Callable[[], EvalResult], *, rerun: bool = False) -> StoredEval:
        """The stored evaluation, or ``compute()`` stored and returned.

        ``rerun`` computes again and replaces the stored answer (one answer per question, the newest).
        """
        _sha(q.diffusion_sha256, "diffusion sha256")
        for what, sha in (("guidance", q.guidance_sha256), ("guidance2", q.guidance2_sha256),
                          ("policy", q.policy_sha256)):
            _sha(sha, f"{what} sha256", optional=True)
        if not rerun:
            found = self.get_eval(q)
            if found is not None:
                return found
        return self.put_eval(q, compute(), rerun=rerun)

    def put_eval(self, q: EvalQuestion, result: EvalResult, *, rerun: bool = False) -> StoredEval:
        """Store ``result`` as the answer to ``q``: kept if one is stored already, unless ``rerun``."""
        _sha(q.diffusion_sha256, "diffusion sha256")
        for what, sha in (("guidance", q.guidance_sha256), ("guidance2", q.guidance2_sha256),
                          ("policy", q.policy_sha256)):
            _sha(sha, f"{what} sha256", optional=True)
        key = q.eval_key

        def txn(s: Session) -> StoredEval:
            row = s.scalar(select(EvalResultRow).where(EvalResultRow.eval_key == key).with_for_update())
            if row is not None and not rerun:
                return _eval_entity(row)
            if row is None:
                row = EvalResultRow(
                    eval_key=key, composition_key=q.composition_key, policy_sha256=q.policy_sha256,
                    diffusion_sha256=q.diffusion_sha256, guidance_sha256=q.guidance_sha256,
                    guidance2_sha256=q.guidance2_sha256, settings_digest=q.settings_digest, policy_ref=q.policy_ref,
                    diffusion_ref=q.diffusion_ref, guidance_ref=q.guidance_ref, guidance2_ref=q.guidance2_ref,
                    composition_json=canonical_json(q.composition), env_id=q.env_id, env_version=q.env_version,
                    env_digest=q.env_digest, seed=q.seed, episodes=q.episodes, num_envs=q.num_envs)
                s.add(row)
            _fill_eval(row, q, result)
            s.flush()
            return _eval_entity(row, computed=True)

        return self._db.write(txn)

    def list_eval(self, *, composition_key: str | None = None, diffusion_sha256: str | None = None,
                  guidance_sha256: str | None = None, env_id: str | None = None) -> list[StoredEval]:
        """Stored evaluations matching every given filter (guidance matches either slot), oldest first."""
        q = select(EvalResultRow)
        for col, val in ((EvalResultRow.composition_key, composition_key),
                         (EvalResultRow.diffusion_sha256, diffusion_sha256), (EvalResultRow.env_id, env_id)):
            if val is not None:
                q = q.where(col == val)
        if guidance_sha256 is not None:
            q = q.where((EvalResultRow.guidance_sha256 == guidance_sha256)
                        | (EvalResultRow.guidance2_sha256 == guidance_sha256))
        with self._db.read() as s:
            return [_eval_entity(r) for r in s.scalars(q.order_by(EvalResultRow.created_at, EvalResultRow.id))]
