"""The pipeline never imports the report package (issue 21): the report is
composed after it by :mod:`arcs.survey`."""

import ast
from pathlib import Path

import arcs.pipeline

PIPELINE = Path(arcs.pipeline.__file__).parent


def _imports(path: Path):
    """Every module name an ``import``, ``from ... import`` or
    ``importlib.import_module("...")`` / ``_optional("...")`` in ``path`` names."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                yield node.lineno, node.module
                for a in node.names:
                    yield node.lineno, f"{node.module}.{a.name}"
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in ("import_module", "_optional", "__import__"):
                yield node.lineno, node.args[0].value


def test_pipeline_imports_nothing_from_report():
    files = sorted(PIPELINE.rglob("*.py"))
    assert len(files) > 10
    bad = [f"{p.relative_to(PIPELINE)}:{ln}: {name}" for p in files for ln, name in _imports(p)
           if name == "arcs.report" or name.startswith("arcs.report.")
           or name in ("arcs.survey", "arcs.cli")]
    assert not bad, "arcs/pipeline imports the report (or its composer):\n" + "\n".join(bad)


def test_the_check_sees_each_form(tmp_path):
    p = tmp_path / "x.py"
    p.write_text("import arcs.report\nfrom arcs import report\nfrom arcs.report.models import PlyWriter\n"
                 "def f():\n    return _optional('arcs.report.models')\n")
    names = [n for _, n in _imports(p)]
    assert {"arcs.report", "arcs.report.models"} <= set(names)
