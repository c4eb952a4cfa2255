"""The public API: ``jaxmpc.__all__``, its reference page, and the layering of the modules."""

import ast
import pathlib
import re

import jaxmpc
import jaxmpc.plots
import jaxmpc.rotations

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "jaxmpc"
API_DOC = ROOT / "docs" / "api.md"
# Prose a user reads: every ``jaxmpc.<name>`` it uses must be public.
USER_DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "notebooks").glob("*.ipynb"))]
MAX_MODULE_LINES = 600


def _documented():
    return re.findall(r"^\| `([\w.]+)` \|", API_DOC.read_text(), flags=re.M)


def test_all_is_the_namespace():
    public = {n for n in dir(jaxmpc) if not n.startswith("_")} - {"rotations", "plots"}
    assert set(jaxmpc.__all__) == public
    assert len(jaxmpc.__all__) == len(set(jaxmpc.__all__))
    for name in jaxmpc.__all__:
        assert getattr(jaxmpc, name) is not None, name


def test_api_page_lists_every_public_name_once():
    expected = list(jaxmpc.__all__)
    expected += [f"rotations.{n}" for n in sorted(n for n in dir(jaxmpc.rotations) if not n.startswith("_"))]
    expected += [f"plots.{n}" for n in sorted(n for n in dir(jaxmpc.plots) if not n.startswith("_"))]
    documented = _documented()
    assert len(documented) == len(set(documented))
    assert sorted(documented) == sorted(expected)


def test_docs_use_only_public_names():
    private = {}
    for path in USER_DOCS:
        for name in re.findall(r"\bjaxmpc\.([A-Za-z_]\w*)", path.read_text()):
            if name not in jaxmpc.__all__ and name not in ("rotations", "plots", "__version__") \
                    and not name.startswith("_"):
                private.setdefault(path.name, set()).add(name)
    assert not private, private


def _imports(path):
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxmpc."):
            out.add(node.module.split(".")[1])
        elif isinstance(node, ast.ImportFrom) and node.module == "jaxmpc":
            out.update(a.name for a in node.names)
    return out


def test_modules_are_small_and_layered():
    """No module over ~600 lines; the import graph among the modules has no cycle."""
    modules = {p.stem: p for p in PACKAGE.glob("*.py")}
    lengths = {name: len(p.read_text().splitlines()) for name, p in modules.items()}
    assert max(lengths.values()) <= MAX_MODULE_LINES, sorted(lengths.items(), key=lambda kv: -kv[1])[:3]
    graph = {name: _imports(p) & set(modules) - {name} for name, p in modules.items() if name != "__init__"}
    state = {}

    def visit(node, path):
        state[node] = "open"
        for dep in graph.get(node, ()):
            if state.get(dep) == "open":
                raise AssertionError("import cycle: " + " -> ".join(path + [dep]))
            if dep not in state:
                visit(dep, path + [dep])
        state[node] = "done"

    for name in graph:
        if name not in state:
            visit(name, [name])
