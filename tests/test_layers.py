"""The library's layers, read from the source with ``ast``: imports point down only, and no
module imports another module's private name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import dronelib

PACKAGE = Path(dronelib.__file__).parent
#: Bottom first; a module may import from its own layer and the layers before it.
LAYERS = ("common", "env", "solve", "learn", "assign", "benchmark", "study", "viz")


def modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def layer_of(module: str) -> str | None:
    """``dronelib.env.delivery`` -> ``env``; None for ``dronelib`` itself or other packages."""
    parts = module.split(".")
    return parts[1] if parts[0] == "dronelib" and len(parts) > 1 else None


def dotted(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(source: str, module: str, is_package: bool) -> list[tuple[int, str, list[str]]]:
    """``(line, module, names)`` of every import in ``source``, relative ones resolved."""
    here = module.split(".") if is_package else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(here[: len(here) - node.level + 1] + ([base] if base else []))
            out.append((node.lineno, base, [alias.name for alias in node.names]))
    return out


def layer_problems(source: str, module: str, is_package: bool = False) -> list[str]:
    """Upward imports and imports of private names in the source of ``module``."""
    own = layer_of(module)
    problems = []
    for line, target_module, names in imports(source, module, is_package):
        target = layer_of(target_module)
        if target is None:
            continue
        if own is not None and target in LAYERS and LAYERS.index(target) > LAYERS.index(own):
            problems.append(f"line {line}: {own} imports {target_module} (layer {target})")
        private = [n for n in names if n.startswith("_")]
        private += [p for p in target_module.split(".") if p.startswith("_") and p != "__main__"]
        if private:
            problems.append(f"line {line}: imports private {private} from {target_module}")
    return problems


def test_every_module_sits_in_a_layer():
    for path in modules():
        layer = layer_of(dotted(path))
        assert layer is None or layer in LAYERS, f"{path}: {layer!r} is not one of {LAYERS}"


@pytest.mark.parametrize("path", modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_down_and_skip_private_names(path):
    found = layer_problems(path.read_text(), dotted(path), path.name == "__init__.py")
    assert not found, f"{path}:\n" + "\n".join(found)


@pytest.mark.parametrize(
    "source, module, expected",
    [
        ("from dronelib.viz.render import draw", "dronelib.env.delivery", "layer viz"),
        ("from ..study import results", "dronelib.learn.dqn", "layer study"),
        ("import dronelib.learn.dqn", "dronelib.solve.exact", "layer learn"),
        ("from dronelib.learn.sumtree import _as_indices", "dronelib.learn.replay", "private"),
        ("from dronelib.env._hidden import x", "dronelib.solve.exact", "private"),
    ],
)
def test_the_checker_catches_upward_and_private_imports(source, module, expected):
    found = layer_problems(source, module)
    assert found and expected in found[0]


def test_the_checker_allows_downward_and_sideways_imports():
    source = "from dronelib.env.maps import GridMap\nfrom . import rollout\nimport numpy"
    assert layer_problems(source, "dronelib.env.delivery") == []
    assert layer_problems("from dronelib.env import delivery", "dronelib.viz.render") == []
