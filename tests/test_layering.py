"""The layering rule of docs/design.md: imports only point down."""

import ast
from pathlib import Path

import xavatar

LAYERS = {  # package → layer number; a module may import only from layers ≤ its own
    "errors": 0, "validate": 0, "io": 0,
    "body": 1,
    "data": 2, "render": 2, "model": 2,
    "train": 3, "animate": 3, "eval": 3, "register": 3,
    "cli": 4, "demo": 4,
}  # fmt: skip


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return {n.split(".")[1] for n in names if n.startswith("xavatar.") and n.count(".") >= 1}


def test_imports_only_point_down():
    root = Path(xavatar.__file__).parent
    violations = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root)
        top = rel.parts[0].removesuffix(".py")
        if top == "__init__":
            continue
        assert top in LAYERS, f"{rel}: add its package to LAYERS"
        for dep in _imports(path):
            if LAYERS.get(dep, 99) > LAYERS[top]:
                violations.append(f"{rel} imports xavatar.{dep}")
    assert not violations, violations
