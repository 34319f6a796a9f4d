"""The one exception hierarchy of modhub.

Every error a user can cause derives from :class:`ModhubError`. The CLI catches exactly this
class and prints ``error: <message>`` on one line with a non-zero exit code, so a message must
be complete on its own: say what was given, what was expected, and what to do next.
Each subclass carries an ``exit_code`` so scripts can tell failure kinds apart.
"""

from __future__ import annotations


class ModhubError(Exception):
    """Base class: a clear, user-facing failure (never a bug)."""

    exit_code: int = 1


class ConfigError(ModhubError):
    """A configuration value or combination of options is invalid."""

    exit_code = 2


class InvalidRef(ModhubError):
    """A reference string does not follow the ref grammar (see registry/FORMAT.md)."""

    exit_code = 2


class NotFound(ModhubError):
    """A ref, alias, artifact or report does not exist in the hub."""

    exit_code = 3


class AmbiguousRef(ModhubError):
    """A ref (e.g. a sha256 prefix, or a name without kind) matches more than one artifact."""

    exit_code = 3


class ArtifactCorrupt(ModhubError):
    """A stored file does not match its recorded hash or header: tampered, truncated or damaged."""

    exit_code = 4


class UnsafeFormat(ModhubError):
    """A file is not a safetensors file (pickle, .pt, zip...): refused without running any of it."""

    exit_code = 4


class ManifestError(ModhubError):
    """An artifact manifest is missing or fails validation."""

    exit_code = 2


class AliasConflict(ModhubError):
    """An alias compare-and-swap failed: the alias does not point where ``--expect`` said."""

    exit_code = 5


class SchemaOutdated(ModhubError):
    """The database schema is older (or newer) than this code; run ``modhub db upgrade``."""

    exit_code = 6


class DatasetFormatError(ModhubError):
    """A dataset file has missing keys, mismatched lengths, NaNs or wrong dtypes."""

    exit_code = 2


class ShapeMismatch(ModhubError):
    """Tensors, spaces or modules have incompatible shapes."""

    exit_code = 2


class IncompatibleComposition(ModhubError):
    """The composer refused a guidance/diffusion pairing (FAIL verdict without ``--force``)."""

    exit_code = 7

    @classmethod
    def refuse_fail(cls, verdict: str, force: bool, reason: str) -> bool:
        """The one compatibility decision, shared by composing and by frozen-guidance training.

        A ``FAIL`` verdict raises this error with ``reason`` unless ``force``; ``WARN`` and ``PASS``
        go ahead. Returns ``forced``: true exactly when a FAIL was overridden, which both callers
        record (the policy's composition, the trained artifact's manifest). It lives with the error
        because ``training`` may import neither ``compose`` (its own layer) nor ``hub`` (above it);
        the verdict is a plain string (``compose.checks.Status`` is a StrEnum, so it compares equal).
        """
        if verdict == "FAIL" and not force:
            raise cls(reason)
        return verdict == "FAIL"


class TrainingDiverged(ModhubError):
    """A loss became NaN/inf or exploded; the last good checkpoint is kept."""

    exit_code = 8


class TrainingInterrupted(ModhubError):
    """SIGINT/SIGTERM stopped a run after its current step; a checkpoint of that step was saved first.

    The exit code is a shell's for the signal (128 + its number: 130 for Ctrl-C, 143 for SIGTERM).
    """

    exit_code = 130

    def __init__(self, message: str, signum: int = 2) -> None:
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum


class MissingDependency(ModhubError):
    """An optional dependency (gymnasium, matplotlib, psycopg, ray...) is not installed."""

    exit_code = 9


class RolloutError(ModhubError):
    """A policy misbehaved during a rollout (wrong action shape, NaN/inf actions)."""

    exit_code = 10


class RegistryUnavailable(ModhubError):
    """The registry database cannot be reached or stayed locked/busy through every retry."""

    exit_code = 10


class AuthRequired(ModhubError):
    """A hub server needs a token and none (or an unknown, revoked one) was given (HTTP 401)."""

    exit_code = 11


class PermissionDenied(ModhubError):
    """A hub server token lacks the scope an operation needs (read < write < admin; HTTP 403)."""

    exit_code = 11


class PayloadTooLarge(ModhubError):
    """An upload to a hub server exceeds its size cap (HTTP 413); nothing was stored."""

    exit_code = 12


class ServerError(ModhubError):
    """A hub server could not be reached, or answered with something that is not a modhub answer."""

    exit_code = 10
