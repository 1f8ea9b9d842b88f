"""The package's structure, checked by reading every import statement (nothing is imported).

* Dependencies run one way: core -> model -> dose -> optimize -> evaluate -> report -> dicom
  -> drivers (bench, reproduce, beyond, dicom.roundtrip, dicom.bench) -> cli.
* DICOM sits at the edge: ``ipao.dicom`` may import every package below it, and only the
  drivers and the command line import it (its own round trip and bench are drivers).
* No import circle among modules, at any depth (an import inside a function counts: it still
  ties the two modules together).
* The rooms split out of larger modules keep their boundaries (:data:`BOUNDARIES`), the store
  is imported through its one public surface, the package imports itself relatively and the
  command line through ``ipao.``.
* No module is over :data:`MAX_LINES` lines unless its docstring says why, in a line that starts
  with ``Size:`` followed by the reason (for example ``Size: one schema for every TOML table;
  ...``). A ``Size:`` line on a module within the limit is stale and fails too.
"""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAYERS = ["core", "model", "dose", "optimize", "evaluate", "report", "dicom", "drivers", "cli"]
#: The drivers, by their name below ``ipao.``: modules that run stages (a dotted name is a
#: driver inside a subpackage: the DICOM round trip and bench live with the DICOM code).
DRIVERS = {"bench", "reproduce", "beyond", "dicom.roundtrip", "dicom.bench", "validate_dose",
           "halo_commissioning", "dicom.registration_compare", "commission_depth_dose"}
#: Where each import package lives in the checkout (``ipao.cli`` is shipped from cli/).
ROOTS = {"ipao": REPO / "pipeline", "ipao.cli": REPO / "cli"}
MAX_LINES = 600
SIZE_MARKER = "Size:"
#: Modules over the limit left alone while another change rewrites them (module -> why). Each
#: entry must still be needed: the test fails once the module is short or gives its reason.
PENDING_SIZE: dict[str, str] = {}
#: (importer, imported): the first may not import the second, directly or through a submodule.
BOUNDARIES = [
    # the configuration and the store share the contract's numbers through core.schema
    ("ipao.core.config", "ipao.core.store"),
    ("ipao.core.schema", "ipao"),
    # the three rooms of the store: typed readers below the spot-data file and the plans
    ("ipao.core.store.typed", "ipao.core.store.spot_data"),
    ("ipao.core.store.typed", "ipao.core.store.plans"),
    ("ipao.core.store.plans", "ipao.core.store.spot_data"),
    # the breathing model knows nothing of what the controller observes and predicts
    ("ipao.model.motion", "ipao.model.prediction"),
    # the phantom's rooms: anatomy -> deformation -> calibration -> phantom
    ("ipao.model.anatomy", "ipao.model.deformation"),
    ("ipao.model.anatomy", "ipao.model.calibration"),
    ("ipao.model.anatomy", "ipao.model.phantom"),
    ("ipao.model.deformation", "ipao.model.calibration"),
    ("ipao.model.deformation", "ipao.model.phantom"),
    ("ipao.model.calibration", "ipao.model.phantom"),
    # the report's method names and colours are shared, not borrowed from the tables
    ("ipao.report.methods", "ipao"),
    ("ipao.report.figures", "ipao.report.tables"),
]
#: Packages whose submodules are private: everything outside imports the package itself.
ONE_SURFACE = ["ipao.core.store"]


def _files() -> list[Path]:
    return sorted(p for root in ROOTS.values() for p in root.rglob("*.py"))


def _module_name(path: Path, roots: dict[str, Path] = ROOTS) -> str:
    package, root = max(((k, v) for k, v in roots.items() if path.is_relative_to(v)),
                        key=lambda kv: len(kv[1].parts))
    parts = [*package.split("."), *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "ipao" or len(parts) < 2:
        return None
    top = ("drivers" if parts[1] in DRIVERS or ".".join(parts[1:3]) in DRIVERS
           else parts[1])
    return LAYERS.index(top) if top in LAYERS else None


def _statements(path: Path, roots: dict[str, Path] = ROOTS):
    """``(line, target, imported names, relative, bare)`` of every import statement;
    ``from . import x`` (``bare``) has the package as its target and ``("x",)`` as its names.
    Outside ``roots`` (the tests) relative imports are skipped."""
    inside = any(path.is_relative_to(r) for r in roots.values())
    me = _module_name(path, roots) if inside else ""
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, (), False, False
        elif isinstance(node, ast.ImportFrom):
            if node.level and not inside:
                continue
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield (node.lineno, target, tuple(a.name for a in node.names), bool(node.level),
                   node.module is None)


def _imports(path: Path, roots: dict[str, Path] = ROOTS):
    """``(line, target)``: the module of every import, ``from . import x`` as ``pkg.x``."""
    for line, target, names, _, bare in _statements(path, roots):
        if bare:
            for name in names:
                yield line, f"{target}.{name}"
        else:
            yield line, target


def _modules(roots: dict[str, Path] = ROOTS) -> dict[str, Path]:
    files = sorted(p for root in roots.values() for p in root.rglob("*.py"))
    return {_module_name(f, roots): f for f in files}


def _graph(roots: dict[str, Path] = ROOTS) -> dict[str, dict[str, tuple[Path, int]]]:
    """Module -> {imported module: (file, line)}, over the modules of ``roots``.

    ``from X import a`` is an edge to ``X.a`` when that is a module, else to ``X`` (or the
    nearest package above it that is one); imports of other packages are left out."""
    modules = _modules(roots)

    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, dict[str, tuple[Path, int]]] = {m: {} for m in modules}
    for me, f in modules.items():
        for line, target, names, _, _ in _statements(f, roots):
            hits = [f"{target}.{n}" for n in names if f"{target}.{n}" in modules] or [target]
            for hit in hits:
                mod = known(hit)
                if mod is not None and mod != me:
                    graph[me].setdefault(mod, (f, line))
    return graph


def _cycles(graph: dict[str, dict]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _describe_cycle(graph, comp: list[str]) -> str:
    edges = [f"  {a} -> {b} ({f.relative_to(REPO) if f.is_relative_to(REPO) else f.name}:{line})"
             for a in comp for b, (f, line) in sorted(graph[a].items()) if b in comp]
    return "import circle among " + ", ".join(comp) + ":\n" + "\n".join(edges)


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _size_reason(path: Path) -> str | None:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    for line in doc.splitlines():
        if line.strip().startswith(SIZE_MARKER):
            return line.strip()[len(SIZE_MARKER):].strip()
    return None


def test_imports_run_one_way():
    files = _files()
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
    root = tmp_path / "pipeline"
    (root / "model").mkdir(parents=True)
    bad = root / "model" / "_probe_upward.py"
    bad.write_text("from ..optimize import objectives\n")
    assert any(_layer(t) == LAYERS.index("optimize") for _, t in _imports(bad, {"ipao": root}))


def _dicom_imported_from_below(files: list[Path], roots: dict[str, Path] = ROOTS) -> list[str]:
    """Imports of ``ipao.dicom`` by modules outside it and below the drivers."""
    wrong = []
    for f in files:
        me = _module_name(f, roots)
        mine = _layer(me)
        if _within(me, "ipao.dicom") or mine is None or mine >= LAYERS.index("drivers"):
            continue
        for line, target in _imports(f, roots):
            if _within(target, "ipao.dicom"):
                where = f.relative_to(REPO) if f.is_relative_to(REPO) else f
                wrong.append(f"{where}:{line} imports {target} (only the drivers and the "
                             "command line may import ipao.dicom)")
    return wrong


def test_only_the_drivers_and_the_cli_import_dicom():
    """``ipao.dicom`` is the edge: no module below the drivers, outside the package, imports it
    (said apart from the layer order, so that a reordered LAYERS cannot void it)."""
    assert all(_layer(f"ipao.{d}") == LAYERS.index("drivers") for d in DRIVERS)
    assert _layer("ipao.dicom.read") == LAYERS.index("dicom")
    wrong = _dicom_imported_from_below(_files())
    assert not wrong, "\n".join(wrong)


def test_the_dicom_checker_sees_an_import_from_below(tmp_path):
    """A dose module importing the DICOM package is caught; a driver importing it is not."""
    root = tmp_path / "pipeline"
    for folder in ("dose", "dicom"):
        (root / folder).mkdir(parents=True)
    (root / "dose" / "_probe.py").write_text("from ..dicom import read\n")
    (root / "dicom" / "read.py").write_text("from ..dose import bragg\n")
    (root / "reproduce.py").write_text("from .dicom.read import x\n")
    wrong = _dicom_imported_from_below(sorted(root.rglob("*.py")), {"ipao": root})
    assert len(wrong) == 1 and "_probe.py:1 imports ipao.dicom " in wrong[0], wrong


def test_no_import_circle():
    graph = _graph()
    assert len(graph) > 40
    found = _cycles(graph)
    assert not found, "\n".join(_describe_cycle(graph, c) for c in found)


def test_the_circle_checker_sees_a_circle(tmp_path):
    """Three modules in a ring, one edge through ``from . import`` and one inside a function,
    and a package whose __init__ re-exports a submodule (not a circle)."""
    pkg = tmp_path / "ipao"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("def f():\n    from .c import g\n    return g\n")
    (pkg / "c.py").write_text("from .a import x\n")
    (pkg / "sub" / "__init__.py").write_text("from .inner import y\n")
    (pkg / "sub" / "inner.py").write_text("from ..a import x\nfrom . import other\n")
    (pkg / "sub" / "other.py").write_text("import numpy\n")
    graph = _graph({"ipao": pkg})
    assert graph["ipao.a"] == {"ipao.b": (pkg / "a.py", 1)}
    assert "ipao.sub.other" in graph["ipao.sub.inner"]
    assert _cycles(graph) == [["ipao.a", "ipao.b", "ipao.c"]]


def test_rooms_keep_their_boundaries():
    graph = _graph()
    for importer, imported in BOUNDARIES:  # a renamed module must not void its rule
        assert any(_within(m, importer) for m in graph), f"no module {importer}"
        assert any(_within(m, imported) for m in graph), f"no module {imported}"
    wrong = [f"{f.relative_to(REPO)}:{line}: {me} imports {target} ({importer} may not import "
             f"{imported})"
             for me, targets in graph.items() for target, (f, line) in targets.items()
             for importer, imported in BOUNDARIES
             if _within(me, importer) and _within(target, imported)]
    assert not wrong, "\n".join(wrong)


def test_the_controllers_knowledge_has_its_own_room():
    """What the IPAO controller observes and predicts is model.prediction, not model.motion."""
    def names(module_path: Path) -> set[str]:
        tree = ast.parse(module_path.read_text())
        return {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)}

    model = REPO / "pipeline" / "model"
    controller = {"ObservedBreathing", "LookAheadError", "Predictor", "current_angle",
                  "predict_phases_periodic", "predict_phases_new_field"}
    assert controller <= names(model / "prediction.py")
    assert not controller & names(model / "motion.py")


def test_packages_with_one_surface_are_imported_through_it():
    """``ipao.core.store`` is imported as the package, never through its submodules (tests
    included), except by its own modules."""
    modules = _modules()
    wrong = []
    for f in _files() + sorted((REPO / "tests").rglob("*.py")):
        me = _module_name(f) if any(f.is_relative_to(r) for r in ROOTS.values()) else "tests"
        for line, target, names, _, _ in _statements(f):
            for sub in [target, *(f"{target}.{n}" for n in names)]:
                for pkg in ONE_SURFACE:
                    if sub in modules and _within(sub, pkg) and sub != pkg \
                            and not _within(me, pkg):
                        wrong.append(f"{f.relative_to(REPO)}:{line} imports {sub} "
                                     f"(import {pkg} instead)")
    assert not wrong, "\n".join(wrong)


def test_the_package_imports_itself_relatively_and_the_cli_through_ipao():
    wrong = []
    for f in _files():
        in_cli = f.is_relative_to(ROOTS["ipao.cli"])
        for line, target, _, relative, _ in _statements(f):
            if in_cli and relative:
                wrong.append(f"{f.relative_to(REPO)}:{line}: a relative import in the command "
                             f"line (write `ipao.`{target[len('ipao'):]})")
            if not in_cli and not relative and _within(target, "ipao"):
                wrong.append(f"{f.relative_to(REPO)}:{line}: `{target}` imported absolutely "
                             "inside the package (use a relative import)")
        for node in ast.walk(ast.parse(f.read_text())):
            if in_cli and isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(
                    node.func, "id", "")) in ("import_module", "__import__"):
                wrong.append(f"{f.relative_to(REPO)}:{node.lineno}: a module imported by a "
                             "string (import it by name, so tools that follow imports see it)")
    assert not wrong, "\n".join(wrong)


def test_no_module_is_over_the_limit_without_a_stated_reason():
    long, stale, settled = [], [], []
    for f in _files():
        n = len(f.read_text().splitlines())
        reason = _size_reason(f)
        name = _module_name(f)
        if reason is not None and len(reason.split()) < 3:
            long.append(f"{f.relative_to(REPO)}: '{SIZE_MARKER}' line gives no reason")
        if n > MAX_LINES and reason is None and name not in PENDING_SIZE:
            long.append(f"{f.relative_to(REPO)}: {n} lines > {MAX_LINES}; split it along its "
                        f"concepts or give the reason in a '{SIZE_MARKER} ...' line of its "
                        "docstring")
        if n <= MAX_LINES and reason is not None:
            stale.append(f"{f.relative_to(REPO)}: {n} lines, within the limit: remove its stale "
                         f"'{SIZE_MARKER}' line")
        if name in PENDING_SIZE and (n <= MAX_LINES or reason is not None):
            settled.append(f"{name}: no longer pending ({n} lines); drop it from PENDING_SIZE")
    assert not long + stale + settled, "\n".join(long + stale + settled)


def test_the_size_marker_is_read_from_the_docstring(tmp_path):
    f = tmp_path / "m.py"
    f.write_text('"""Title.\n\nSize: one table per key; a split scatters them.\n"""\n# Size: no\n')
    assert _size_reason(f) == "one table per key; a split scatters them."
    f.write_text('"""Title."""\n# Size: a comment is not the docstring\n')
    assert _size_reason(f) is None
