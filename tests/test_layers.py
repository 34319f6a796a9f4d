"""The layer rule of DEVELOPERS.md, enforced: a module may import only from lower layers.

Foundation modules (errors, config, settings) may import each other; every other subpackage
may import itself and strictly lower layers. Imports inside functions count too: a lazy import
is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

LAYERS: dict[str, int] = {
    "errors": 0, "config": 0, "settings": 0,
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
            found.append((node.lineno, mod))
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


def test_layers_are_respected() -> None:
    bad = _violations()
    if bad:
        pytest.fail("layer violations:\n" + "\n".join(bad))


def test_contract_folders_hold_no_python() -> None:
    root = PKG.parent
    for folder in ("registry", "cli"):
        assert not list((root / folder).rglob("*.py")), f"{folder}/ is a contract folder: no Python"
