"""The layer rule, enforced: a module may import only from lower layers.

README.md ("Layout") states the rule; the order is ``LAYERS`` below. A lower package can then be read, tested
and reused without the ones above it, and no import cycle can form between subpackages.

Foundation modules (errors, config, settings) may import each other; every other subpackage
may import itself and strictly lower layers. Imports inside functions count too: a lazy import
is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

LAYERS: dict[str, int] = {
    "errors": 0, "config": 0, "settings": 0, "rng": 0,
    "data": 1, "nn": 1, "diffusion": 1,
    "guidance": 2,
    "artifacts": 3, "algos": 3, "eval": 3,
    "registry": 4, "compose": 4, "training": 4, "behaviour": 4,
    "hub": 5,
    "bench": 6, "server": 6,
    "cli": 7,
}
PKG = Path(__file__).resolve().parent.parent / "modhub"


def _unit(path: Path) -> str | None:
    rel = path.relative_to(PKG).with_suffix("")
    head = rel.parts[0]
    if head in ("__init__", "__main__", "assets"):
        return None
    return head


def _imports(tree: ast.AST, path: Path) -> list[tuple[int, str]]:
    found: list[tuple[int, str]] = []
    pkg_parts = ("modhub", *path.relative_to(PKG).parent.parts)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[: len(pkg_parts) - node.level + 1]
                mod = ".".join(base + ((node.module,) if node.module else ()))
            else:
                mod = node.module or ""
            # Each imported name as a possible submodule: ``from modhub import hub`` and
            # ``from .. import hub`` import ``modhub.hub``, not just ``modhub``. A name that is
            # not a subpackage (``from modhub.registry import Hub``) keeps the module's target.
            found += [(node.lineno, f"{mod}.{a.name}") for a in node.names if a.name != "*"]
    return [(ln, m) for ln, m in found if m == "modhub" or m.startswith("modhub.")]


def _violations() -> list[str]:
    bad: list[str] = []
    for path in sorted(PKG.rglob("*.py")):
        unit = _unit(path)
        if unit is None:
            continue
        if unit not in LAYERS:
            bad.append(f"{path}: subpackage {unit!r} has no layer in LAYERS")
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        for lineno, mod in _imports(tree, path):
            parts = mod.split(".")
            if len(parts) < 2:
                continue
            target = parts[1]
            if target == unit or target not in LAYERS:
                continue
            ok = LAYERS[target] < LAYERS[unit] or (LAYERS[target] == LAYERS[unit] == 0)
            if not ok:
                bad.append(f"{path.relative_to(PKG.parent)}:{lineno}: {unit} (layer {LAYERS[unit]}) "
                           f"imports {mod} (layer {LAYERS[target]})")
    return bad


def test_each_imported_name_counts_as_its_subpackage(tmp_path: Path) -> None:
    src = "from modhub import hub\nfrom .. import cli\nfrom ..registry import Hub\nimport modhub.bench\n"
    mods = [m for _, m in _imports(ast.parse(src), PKG / "data" / "x.py")]
    assert [m.split(".")[1] for m in mods] == ["hub", "cli", "registry", "bench"]


def test_layers_are_respected() -> None:
    bad = _violations()
    if bad:
        pytest.fail("layer violations:\n" + "\n".join(bad))


def test_contract_folders_hold_no_python() -> None:
    root = PKG.parent
    for folder in ("registry", "cli"):
        assert not list((root / folder).rglob("*.py")), f"{folder}/ is a contract folder: no Python"
