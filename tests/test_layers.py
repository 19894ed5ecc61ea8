"""The layering of docs/DESIGN.md holds: a lower layer never imports a higher one.

Imports under ``if TYPE_CHECKING:`` are for type annotations only and do not count.
"""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "sitelens"

LAYERS = [
    {"errors", "jsonio", "text", "outdir", "geo"},
    {"io"},
    {"site", "store", "annotations"},
    {"register", "reconstruct", "progress", "volume"},
    {"synth"},
    {"server", "web", "stream_client"},
    {"demo", "commands", "cli", "__main__", "__init__"},
]


def layer_of(top: str) -> int:
    for i, names in enumerate(LAYERS):
        if top in names:
            return i
    raise AssertionError(f"sitelens.{top} is in no layer of docs/DESIGN.md")


def _imports(tree: ast.AST):
    type_only: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in ast.walk(node):
                type_only.add(id(sub))
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sitelens."):
            yield node.lineno, node.module
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("sitelens."):
                    yield node.lineno, a.name


MODULES = sorted(p for p in PKG.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PKG)))
def test_no_upward_import(path):
    rel = path.relative_to(PKG)
    top = rel.parts[0].removesuffix(".py")
    mine = layer_of(top)
    bad = []
    for line, mod in _imports(ast.parse(path.read_text())):
        other = mod.split(".")[1]
        if layer_of(other) > mine:
            bad.append(f"{rel}:{line} imports {mod}")
    assert not bad, bad
