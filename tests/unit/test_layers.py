"""The import graph follows shared/DESIGN.md's layers: a module imports only modules of lower layers (or
its own part), never a part above it, not even inside a function."""

import ast
from pathlib import Path

import priors3d

LIB = Path(priors3d.__file__).resolve().parent

#: part of the package -> layer, bottom to top (DESIGN.md: geometry -> representations -> fusion -> data ->
#: synth -> nn -> models -> eval -> train -> bench -> reproduce -> cli; viz beside, used from the top).
#: eval sits below train: evaluators take a model object (the 2D encoder's trainer reports its validation
#: mIoU), and loading trained checkpoints is the trainers' business.
LAYERS = {
    "classes": 0, "io": 0, "validation": 0, "memory": 0,
    "geometry": 1,
    "representations": 2,
    "fusion": 3,
    "data": 4,
    "synth": 5,
    "nn": 6,
    "models": 7,
    "eval": 8,
    "train": 9,
    "bench": 10, "benchmark": 10,  # bench: speed benchmarks; benchmark: the data-efficient protocols (Chapter 5)
    "viz": 11, "report": 11, "teaching": 11,
    "reproduce": 12,
    "cli": 13, "__init__": 13,
    "__main__": 14,
}


def _part(module_path: Path) -> str:
    rel = module_path.relative_to(LIB)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_parts(path: Path) -> set[str]:
    """Parts of priors3d that ``path`` imports (absolute or relative, at any depth of the file)."""
    tree = ast.parse(path.read_text())
    package = path.relative_to(LIB).parent.parts
    parts = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                target = list(base) + (node.module.split(".") if node.module else [])
                names = [target + [a.name] for a in node.names] if not node.module else [target]
            elif node.module and node.module.split(".")[0] == "priors3d":
                names = [node.module.split(".")[1:] or [a.name for a in node.names][:1]]
            else:
                continue
            for target in names:
                if target:
                    parts.add(target[0])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                bits = alias.name.split(".")
                if bits[0] == "priors3d" and len(bits) > 1:
                    parts.add(bits[1])
    return parts


def test_the_parser_sees_relative_imports_inside_functions():
    # reproduce.py imports the dataset generator inside a step function, and data at module level
    assert {"synth", "data", "io"} <= _imported_parts(LIB / "reproduce.py")


def test_every_part_has_a_layer():
    parts = {_part(p) for p in LIB.rglob("*.py")}
    assert parts <= set(LAYERS), f"parts without a layer in this test: {sorted(parts - set(LAYERS))}"


def test_no_module_imports_a_layer_above_it():
    violations = []
    for path in sorted(LIB.rglob("*.py")):
        own = _part(path)
        for part in _imported_parts(path):
            if part != own and part in LAYERS and LAYERS[part] >= LAYERS[own]:
                violations.append(f"{path.relative_to(LIB)} ({own}, layer {LAYERS[own]}) imports {part} "
                                  f"(layer {LAYERS[part]})")
    assert not violations, "\n".join(violations)
