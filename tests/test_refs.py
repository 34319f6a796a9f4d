"""The ref grammar: round trips (hypothesis), the issue's examples, and clear errors."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from modhub.artifacts import KINDS
from modhub.errors import InvalidRef
from modhub.registry.refs import Ref, format_ref, parse_ref, validate_alias

names = st.from_regex(r"[a-z0-9][a-z0-9._-]{0,20}", fullmatch=True)
aliases = st.from_regex(r"[a-z][a-z0-9_.-]{0,12}", fullmatch=True).filter(
    lambda a: a not in ("latest", "sha256") and not (a[0] == "v" and a[1:].isdigit()))
digests = st.from_regex(r"[0-9a-f]{8,64}", fullmatch=True)


@st.composite
def refs(draw: st.DrawFn) -> Ref:
    kind = draw(st.none() | st.sampled_from(KINDS))
    sel = draw(st.sampled_from(["none", "version", "latest", "alias"]))
    return Ref(
        name=draw(names), kind=kind,
        version=draw(st.integers(1, 10**9)) if sel == "version" else None,
        alias=draw(aliases) if sel == "alias" else None,
        latest=sel == "latest",
        digest=draw(st.none() | digests),
    )


@given(refs())
def test_format_then_parse_round_trips(ref: Ref) -> None:
    assert parse_ref(str(ref)) == ref


@given(st.text(max_size=40))
def test_arbitrary_text_parses_or_raises_invalid_ref(text: str) -> None:
    try:
        ref = parse_ref(text)
    except InvalidRef as exc:
        assert "expected" in str(exc) or "reserved" in str(exc) or "looks like a version" in str(exc)
    else:
        assert parse_ref(str(ref)) == ref


@pytest.mark.parametrize(("text", "expected"), [
    ("idql:v2", Ref(name="idql", version=2)),
    ("dql:latest", Ref(name="dql", latest=True)),
    ("guidance/hopper-iql@best", Ref(name="hopper-iql", kind="guidance", alias="best")),
    ("guidance/hopper-iql:best", Ref(name="hopper-iql", kind="guidance", alias="best")),
    ("dql@sha256:3f2a9c1e", Ref(name="dql", digest="3f2a9c1e")),
    ("guidance/idql:v2@sha256:3f2a9c1e", Ref(name="idql", kind="guidance", version=2, digest="3f2a9c1e")),
    ("dataset/hopper-medium-v2", Ref(name="hopper-medium-v2", kind="dataset")),
])
def test_issue_examples(text: str, expected: Ref) -> None:
    assert parse_ref(text) == expected


@pytest.mark.parametrize(("text", "fragment"), [
    ("", "empty ref"),
    ("model/x", "unknown kind 'model'"),
    ("x:v0", "no leading zeros"),
    ("x:v01", "no leading zeros"),
    ("x@latest", "reserved"),
    ("x:v2@best", "'@alias', not both"),
    ("x@sha256:xyz", "8-64 lowercase hex"),
    ("x@sha256:abc", "8-64 lowercase hex"),
    ("Hopper", "lowercase"),
    ("a b", "whitespace"),
    ("guidance/a/b", "no '/'"),
    ("x:v1:v2", "more than one ':'"),
])
def test_errors_say_what_was_expected(text: str, fragment: str) -> None:
    with pytest.raises(InvalidRef, match=r"expected|reserved") as info:
        parse_ref(text)
    assert fragment in str(info.value)


def test_aliases_cannot_look_like_versions_or_be_reserved() -> None:
    for bad in ("latest", "v3", "v03", "sha256", "Best", "1st", ""):
        with pytest.raises(InvalidRef):
            validate_alias(bad)
    assert validate_alias("best") == "best"


def test_resolved_form() -> None:
    assert format_ref("guidance", "iql", 2) == "guidance/iql:v2"
    pinned = format_ref("guidance", "iql", 2, "a" * 64)
    assert parse_ref(pinned) == Ref(name="iql", kind="guidance", version=2, digest="a" * 64)
