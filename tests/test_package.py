import subprocess
import sys

import pytest


def test_import_lac_does_not_import_jax():
    code = (
        "import sys, lac; assert hasattr(lac, 'load'); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'tensorflow')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["data", "--help"],
        ["data", "generate", "--help"],
        ["data", "info", "--help"],
        ["train", "--help"],
        ["eval", "--help"],
        ["export", "--help"],
        ["bench", "--help"],
        ["bench", "latency", "--help"],
        ["bench", "plot", "--help"],
        ["report", "--help"],
        ["demo", "--help"],
    ],
)
def test_every_command_has_help(argv):
    r = subprocess.run([sys.executable, "-m", "lac.cli", *argv], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "usage: lac" in r.stdout
    # every help says what the command does, beyond the usage line
    assert len(r.stdout.splitlines()) > 4


def test_python_dash_m_lac_is_the_lac_command_and_the_version_is_written_once():
    import tomllib
    from importlib.metadata import version
    from pathlib import Path

    import lac

    root = Path(__file__).resolve().parents[1]
    declared = tomllib.loads((root / "pyproject.toml").read_text())["project"]["version"]
    assert lac.__version__ == version("lac-rl") == declared
    r = subprocess.run([sys.executable, "-m", "lac", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == f"lac-rl {declared}", r.stderr
    r = subprocess.run([sys.executable, "-m", "lac", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "usage: lac" in r.stdout
    # the version appears nowhere else in the sources
    for py in root.glob("lac/**/*.py"):
        assert f'"{declared}"' not in py.read_text(), py


def test_the_repository_ships_a_license_a_citation_a_changelog_and_type_information():
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    license_text = (root / "LICENSE").read_text()
    assert "Apache License" in license_text and "Version 2.0, January 2004" in license_text
    assert "END OF TERMS AND CONDITIONS" in license_text  # the whole text, not a pointer to it
    assert tomllib.loads((root / "pyproject.toml").read_text())["project"]["license"] == "Apache-2.0"
    cff = (root / "CITATION.cff").read_text()
    assert "cff-version: 1.2.0" in cff and "preferred-citation:" in cff and "doi: 10.1145/3799682.3840726" in cff
    changelog = (root / "CHANGELOG.md").read_text()
    assert "## [Unreleased]" in changelog and "## [0.1.0]" in changelog and "Keep a Changelog" in changelog
    assert (root / "lac" / "py.typed").exists()  # PEP 561: it covers lac.runtime and lac.export


def _package_nodes():
    """``(path relative to the repository, node)`` for every syntax node of every module in lac/."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for py in sorted(root.glob("lac/**/*.py")):
        for node in ast.walk(ast.parse(py.read_text())):
            yield py.relative_to(root).as_posix(), node


def test_no_function_in_the_package_is_over_80_lines():
    """A function a maintainer reads in one screen: none in lac/ runs past 80 lines (docstring included)."""
    import ast

    long = [
        f"{rel}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
        for rel, n in _package_nodes()
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 80
    ]
    assert not long, long


def test_an_import_inside_a_function_outside_the_cli_says_why_it_is_deferred():
    """Modules import at the top. An import inside a function (outside lac/cli, where deferring keeps --help fast)
    defers an optional extra or a heavy import (JAX, the engines) and says which in a comment on its line or the
    line above; it never hides a circle (import-linter's contracts check those)."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    silent = []
    for py in sorted(root.glob("lac/**/*.py")):
        rel = py.relative_to(root).as_posix()
        if rel.startswith("lac/cli/"):
            continue
        lines = py.read_text().splitlines()
        for fn in ast.walk(ast.parse("\n".join(lines))):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    here, above = lines[node.lineno - 1], lines[node.lineno - 2].strip()
                    if "#" not in here and not above.startswith("#"):
                        silent.append(f"{rel}:{node.lineno}: {here.strip()}")
    assert not silent, "\n".join(sorted(set(silent)))


def test_the_package_has_no_import_cycle_not_even_through_a_deferred_import():
    """The module graph of lac (every import statement, those inside functions too, as import-linter's grimp reads
    them; annotations under TYPE_CHECKING aside) has no strongly connected component of two or more modules."""
    import grimp

    graph = grimp.build_graph("lac", exclude_type_checking_imports=True)
    edges = {m: {i for i in graph.find_modules_directly_imported_by(m) if i in graph.modules} for m in graph.modules}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for m in sorted(edges):
        if m not in index:
            visit(m)
    assert len(edges) > 80 and not cycles, cycles


def test_no_module_imports_another_modules_private_name():
    """A name with a leading underscore stays in its module: no ``from lac.x import _name`` anywhere in lac/."""
    import ast

    private = [
        f"{rel}:{node.lineno} {node.module}.{alias.name}"
        for rel, node in _package_nodes()
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("lac")
        for alias in node.names
        if alias.name.startswith("_") and not alias.name.startswith("__")
    ]
    assert not private, private


def test_no_family_name_is_compared_as_a_string_in_the_algorithm_or_the_runs():
    """What differs by family is the family's to say (its Traits, its hooks, its networks): the update, the networks,
    a run's build and the zoo never branch on a family's name. (Per-family tables keyed by name, the FQL paper's
    values in lac/hyperparams.py and the latency bench's method labels, are data, not branches.)"""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    pattern = re.compile(r"family\s*(==|!=|in)\s*[(\"']")
    where = [*root.glob("lac/algo/*.py"), *root.glob("lac/run/*.py"), *root.glob("lac/cli/*.py"),
             *root.glob("lac/export/*.py"), *root.glob("lac/sweep/*.py"), *root.glob("lac/report/*.py")]  # fmt: skip
    found = [f"{py.relative_to(root)}:{i}" for py in where for i, line in enumerate(py.read_text().splitlines(), 1)
             if pattern.search(line)]  # fmt: skip
    assert not found, found
