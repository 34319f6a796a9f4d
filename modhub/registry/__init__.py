"""Where artifacts live: refs, the content-addressed blob store and the SQL registry.

Stores and resolves; never trains.
"""

from modhub.registry.entities import (
    RELATIONS,
    AliasChange,
    ArtifactDetails,
    ArtifactVersion,
    ExportReport,
    GcReport,
    LineageEntry,
    VerifyProblem,
    VerifyReport,
)
from modhub.registry.protocol import Store
from modhub.registry.refs import Ref, format_ref, parse_ref, validate_alias
from modhub.registry.results import CompatQuestion, EvalQuestion, ResultStore, StoredCompat, StoredEval
from modhub.registry.store import Registry
from modhub.registry.writes import Earlier, LineageSpec, NewVersion

__all__ = [
    "RELATIONS",
    "AliasChange",
    "ArtifactDetails",
    "ArtifactVersion",
    "CompatQuestion",
    "Earlier",
    "EvalQuestion",
    "ExportReport",
    "GcReport",
    "LineageEntry",
    "LineageSpec",
    "NewVersion",
    "Ref",
    "Registry",
    "ResultStore",
    "Store",
    "StoredCompat",
    "StoredEval",
    "VerifyProblem",
    "VerifyReport",
    "format_ref",
    "parse_ref",
    "validate_alias",
]
