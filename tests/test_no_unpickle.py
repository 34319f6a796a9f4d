"""No module in ``modhub/`` can unpickle.

No ``torch.load``, ``pickle.load(s)``/``Unpickler`` and no ``allow_pickle`` other than a literal ``False``.

Loading a pickle runs arbitrary code, so "modhub never unpickles" is checked on the source, not
only by feeding pickles to the readers (``tests/test_artifacts.py``, ``tests/test_checkpoint.py``):
a new reader that reached for ``torch.load`` would pass those tests and still be a hole.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "modhub"
# module -> the functions of it that unpickle
UNPICKLERS: dict[str, frozenset[str]] = {
    "torch": frozenset({"load"}),
    "torch.serialization": frozenset({"load"}),
    "pickle": frozenset({"load", "loads", "Unpickler"}),
    "_pickle": frozenset({"load", "loads", "Unpickler"}),
}


def _unpickling_calls(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, what) for every unpickling call or import in ``tree``, aliases followed."""
    modules: dict[str, str] = {}  # local name -> module (``import torch as t`` -> t: torch)
    functions: dict[str, str] = {}  # local name -> "module.function" (``from pickle import loads``)
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    modules[a.asname] = a.name
                else:
                    modules[a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module in UNPICKLERS:
            for a in node.names:
                if a.name in UNPICKLERS[node.module]:
                    functions[a.asname or a.name] = f"{node.module}.{a.name}"
                    found.append((node.lineno, f"from {node.module} import {a.name}"))
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Attribute):
            dotted = [f.attr]
            base: ast.expr = f.value
            while isinstance(base, ast.Attribute):
                dotted.insert(0, base.attr)
                base = base.value
            if isinstance(base, ast.Name) and base.id in modules:
                module = ".".join([modules[base.id], *dotted[:-1]])
                if f.attr in UNPICKLERS.get(module, ()):
                    found.append((node.lineno, f"{module}.{f.attr}(...)"))
        elif isinstance(f, ast.Name) and f.id in functions:
            found.append((node.lineno, f"{functions[f.id]}(...)"))
        for kw in node.keywords:
            if kw.arg == "allow_pickle" and not (isinstance(kw.value, ast.Constant) and kw.value.value is False):
                found.append((node.lineno, f"allow_pickle={ast.unparse(kw.value)}"))
    return found


def test_the_scanner_sees_every_form() -> None:
    src = ("import torch\nimport pickle as pk\nimport numpy as np\nfrom pickle import loads as L\n"
           "torch.load('x')\npk.loads(b'')\nnp.load('x', allow_pickle=True)\nL(b'')\n"
           "np.load('x', allow_pickle=False)\ntorch.save({}, 'x')\n")
    assert sorted(_unpickling_calls(ast.parse(src))) == [
        (4, "from pickle import loads"), (5, "torch.load(...)"), (6, "pickle.loads(...)"),
        (7, "allow_pickle=True"), (8, "pickle.loads(...)"),
    ]


def test_no_module_in_modhub_unpickles() -> None:
    bad = [f"{path.relative_to(PKG.parent)}:{line}: {what}"
           for path in sorted(PKG.rglob("*.py"))
           for line, what in _unpickling_calls(ast.parse(path.read_text(), filename=str(path)))]
    if bad:
        pytest.fail("modhub never unpickles, but:\n" + "\n".join(bad))
