"""The package's dependencies run one way: core -> model -> dose -> optimize -> evaluate ->
report -> drivers (bench, reproduce) -> cli. Checked by reading every import statement."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYERS = ["core", "model", "dose", "optimize", "evaluate", "report", "drivers", "cli"]
DRIVERS = {"bench", "reproduce", "beyond"}


def _module_name(path: Path) -> str:
    if path.is_relative_to(REPO / "cli"):
        parts = ["ipao", "cli", *path.relative_to(REPO / "cli").with_suffix("").parts]
    else:
        parts = ["ipao", *path.relative_to(REPO / "pipeline").with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "ipao" or len(parts) < 2:
        return None
    top = "drivers" if parts[1] in DRIVERS else parts[1]
    return LAYERS.index(top) if top in LAYERS else None


def _imports(path: Path):
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if node.module is None:  # from . import x
                for alias in node.names:
                    yield node.lineno, f"{target}.{alias.name}"
            else:
                yield node.lineno, target


def test_imports_run_one_way():
    files = sorted((REPO / "pipeline").rglob("*.py")) + sorted((REPO / "cli").rglob("*.py"))
    assert len(files) > 40
    wrong = []
    for f in files:
        mine = _layer(_module_name(f))
        if mine is None:  # ipao/__init__.py
            continue
        for line, target in _imports(f):
            theirs = _layer(target)
            if theirs is not None and theirs > mine:
                wrong.append(f"{f.relative_to(REPO)}:{line} imports {target} "
                             f"({LAYERS[mine]} may not import {LAYERS[theirs]})")
    assert not wrong, "\n".join(wrong)


def test_every_subpackage_says_what_it_owns_and_may_import():
    for name in LAYERS:
        if name == "drivers":
            continue
        init = (REPO / "cli" if name == "cli" else REPO / "pipeline" / name) / "__init__.py"
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        assert "May import" in doc, f"{init.relative_to(REPO)} has no 'May import' line"


def test_the_checker_sees_a_violation(tmp_path):
    """The test above could fail: an upward import is detected."""
    bad = REPO / "pipeline" / "model" / "_probe_upward.py"
    bad.write_text("from ..optimize import objectives\n")
    try:
        assert any(_layer(t) == LAYERS.index("optimize") for _, t in _imports(bad))
    finally:
        bad.unlink()
