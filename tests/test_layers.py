"""The package's layers hold: the import-linter contract in pyproject.toml names every top-level part of the
package and is kept, and no import of guardvla inside a function hides a cycle (docs/architecture.md)."""

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "guardvla"
MAX_FUNCTION_IMPORTS = 20
REASONS = ("optional extra", "import cost")


def contract() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"][0]


def top_level_parts() -> set[str]:
    out = set()
    for p in PACKAGE.iterdir():
        if p.is_dir() and (p / "__init__.py").is_file():
            out.add(p.name)
        elif p.suffix == ".py" and p.name != "__init__.py":
            out.add(p.stem)
    return out


def test_the_layers_contract_names_every_top_level_part():
    named = {n.strip() for layer in contract()["layers"] for n in layer.split("|")}
    assert named == top_level_parts(), (f"not in a layer: {sorted(top_level_parts() - named)}; "
                                        f"named but absent: {sorted(named - top_level_parts())}")


def test_lint_imports_keeps_the_contract():
    pytest.importorskip("importlinter")
    exe = Path(sys.executable).with_name("lint-imports")
    res = subprocess.run([str(exe) if exe.is_file() else "lint-imports"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]


def function_level_imports() -> list[tuple[str, int, str]]:
    """(file, line, the line and the one above it) of every import of guardvla inside a function."""
    out = []
    for f in sorted(PACKAGE.rglob("*.py")):
        text = f.read_text()
        lines = text.splitlines()
        for fn in ast.walk(ast.parse(text)):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for n in ast.walk(fn):
                mod = n.module if isinstance(n, ast.ImportFrom) else n.names[0].name if isinstance(n, ast.Import) else ""
                if (mod or "").startswith("guardvla"):
                    out.append((str(f.relative_to(ROOT)), n.lineno, "\n".join(lines[max(0, n.lineno - 2):n.lineno])))
    return out


def test_function_level_imports_are_few_and_say_why():
    found = function_level_imports()
    assert len(found) <= MAX_FUNCTION_IMPORTS, f"{len(found)} function-level imports of guardvla (at most " \
                                               f"{MAX_FUNCTION_IMPORTS}): {[f'{f}:{n}' for f, n, _ in found]}"
    unexplained = [f"{f}:{n}" for f, n, text in found if not any(r in text for r in REASONS)]
    assert not unexplained, f"function-level imports without a comment naming {REASONS}: {unexplained}"


def test_the_function_import_check_sees_a_hidden_import(tmp_path, monkeypatch):
    """The check above can fail: a module with an import inside a function is found."""
    pkg = tmp_path / "src" / "guardvla"
    pkg.mkdir(parents=True)
    (pkg / "x.py").write_text("def f():\n    from guardvla.io import readable\n    return readable\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", pkg)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert [(f, n) for f, n, _ in function_level_imports()] == [("src/guardvla/x.py", 2)]


def _role_literals(tree: ast.AST, role_names: set[str]) -> list[int]:
    """Lines of tuple, list or set literals that name two or more plan roles."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            named = [e.value for e in node.elts if isinstance(e, ast.Constant) and e.value in role_names]
            if len(named) >= 2:
                out.append(node.lineno)
    return out


def test_no_study_keeps_its_own_role_tuple():
    """Studies filter guard/plan.py's role table by property (plan.roles_where); none lists roles of its own."""
    from guardvla.guard.plan import ROLE_TABLE

    found = [f"{p.name}:{line}" for p in sorted((PACKAGE / "experiments").glob("*.py"))
             for line in _role_literals(ast.parse(p.read_text()), set(ROLE_TABLE))]
    assert not found, f"role tuples in studies (use guardvla.guard.plan.roles_where(...)): {found}"


def test_the_role_check_sees_a_tuple():
    from guardvla.guard.plan import ROLE_TABLE

    assert _role_literals(ast.parse('X = ("clean", "null-noise")\nY = ["watermarked"]'), set(ROLE_TABLE)) == [1]


def test_no_study_module_is_over_400_lines():
    long = {p.name: n for p in sorted((PACKAGE / "experiments").glob("*.py"))
            if (n := len(p.read_text().splitlines())) > 400}
    assert not long, f"study modules over 400 lines (split them): {long}"
