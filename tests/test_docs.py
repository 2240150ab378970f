"""Every public function of the library, and every public class with public methods, carries a
docstring with a runnable example (``make test`` runs them as doctests, ``--doctest-modules``)."""

import ast
from pathlib import Path

LIBRARY = Path(__file__).resolve().parents[1] / "sparsebtf"
HANDLER = "cmd_"  # the CLI's argparse handlers: their examples are the README's commands


def _has_example(node: ast.AST) -> bool:
    return ">>>" in (ast.get_docstring(node) or "")


def _public_methods(cls: ast.ClassDef) -> list[ast.FunctionDef]:
    return [
        n
        for n in cls.body
        if isinstance(n, ast.FunctionDef)
        and not n.name.startswith("_")
        and not any(isinstance(d, ast.Name) and d.id == "property" for d in n.decorator_list)
    ]


def test_public_api_has_examples():
    missing = []
    for path in sorted(LIBRARY.rglob("*.py")):
        for node in ast.parse(path.read_text()).body:
            if (
                node.__class__ is ast.FunctionDef
                and not node.name.startswith(("_", HANDLER))
                and not _has_example(node)
            ):
                missing.append(f"{path.relative_to(LIBRARY)}:{node.name}")
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                bases = {getattr(b, "id", getattr(b, "attr", "")) for b in node.bases}
                if bases & {"Protocol", "Exception", "RuntimeWarning"} or any(b.endswith("Error") for b in bases):
                    continue
                methods = _public_methods(node)
                if methods and not (_has_example(node) or any(_has_example(m) for m in methods)):
                    missing.append(f"{path.relative_to(LIBRARY)}:{node.name}")
    assert not missing, "public API without an example: " + ", ".join(missing)


def test_service_functions_are_short():
    """Routes stay a few lines that call the library: no function of service/ is over 60 lines."""
    service = LIBRARY.parent / "service"
    long = []
    for path in sorted(service.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 60:
                long.append(f"{path.relative_to(service)}:{node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert not long, long


def test_library_never_imports_the_service():
    for path in sorted(LIBRARY.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            assert not any(n == "service" or n.startswith("service.") for n in names), path
