"""The package's layers import downwards only: envs and policies know nothing of sources, learners,
training or experiments (a reader can take each layer on its own, and a cycle cannot creep in)."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "src" / "cuprl"
ABOVE = {
    "envs": ("sources", "learners", "training", "experiments", "analysis", "cli"),
    "policies": ("sources", "learners", "training", "experiments", "analysis", "cli"),
    "sources": ("learners", "training", "experiments", "analysis", "cli"),
}


def imported_modules(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


@pytest.mark.parametrize("layer", sorted(ABOVE))
def test_a_layer_imports_nothing_from_the_layers_above_it(layer):
    bad = [f"{f.name} imports {m}" for f in sorted((PKG / layer).glob("*.py")) for m in imported_modules(f)
           if any(m == f"cuprl.{up}" or m.startswith(f"cuprl.{up}.") for up in ABOVE[layer])]
    assert not bad, bad
