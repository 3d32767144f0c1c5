"""The layering rule of docs/design.md: imports only point down, and packages of the same layer
do not import each other (each layer's packages are independent of one another)."""

import ast
from pathlib import Path

import xavatar

LAYERS = {  # package → layer; a module may import its own package and lower layers only
    "errors": 0,
    "validate": 1, "io": 1, "safeload": 1, "progress": 1, "ops": 1,
    "body": 2,
    "render": 3, "model": 3, "fitting": 3,
    "data": 4, "run": 4,
    "train": 5, "register": 5, "motion": 5,
    "methods": 6,
    "animate": 7, "eval": 7,
    "demo": 8, "viewer": 8,
    "cli": 9,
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


def layering_violations(root: Path) -> list[str]:
    violations = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root)
        top = rel.parts[0].removesuffix(".py")
        if top == "__init__":
            continue
        assert top in LAYERS, f"{rel}: add its package to LAYERS"
        for dep in _imports(path) - {top}:
            if LAYERS.get(dep, 99) >= LAYERS[top]:
                kind = "a sibling" if LAYERS.get(dep) == LAYERS[top] else "a higher layer"
                violations.append(f"{rel} imports xavatar.{dep} ({kind})")
    return violations


def test_imports_only_point_down():
    assert not layering_violations(Path(xavatar.__file__).parent)


def test_the_rule_catches_upward_and_sibling_imports(tmp_path):
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "a.py").write_text("from xavatar.train import trainer\n")
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "b.py").write_text("import xavatar.animate.animator\n")
    (tmp_path / "body").mkdir()
    (tmp_path / "body" / "c.py").write_text("from xavatar.errors import XAvatarError\n")
    found = sorted(layering_violations(tmp_path))
    assert found == ["eval/b.py imports xavatar.animate (a sibling)",
                     "model/a.py imports xavatar.train (a higher layer)"]  # fmt: skip
