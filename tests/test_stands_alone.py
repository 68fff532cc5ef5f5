"""The repository stands alone: a clone with no sibling folder has the data the code and
the tests read, and nothing tracked points outside the repository."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_clone_finds_every_dataset_inside_itself(tmp_path):
    clone = tmp_path / "alone" / "regolab"  # no shared/ beside it
    subprocess.run(["git", "clone", "-q", "--depth", "1", f"file://{ROOT}", str(clone)], check=True)
    code = (
        "import nodes.lib.datasets as d, pathlib, sys; "
        "root = pathlib.Path.cwd().resolve(); "
        "ps = [d.KEPLER, d.TEDDY / 'im2.png', d.TEDDY / 'disp2.pgm', d.VENDOR_EDS, d.DRIVE_EDS]; "
        "bad = [str(p) for p in ps if not p.is_file() or root not in p.resolve().parents]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(clone)}
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=clone, env=env, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stdout + r.stderr
    for folder in ("lunar", "stereo/middlebury2003", "canopen"):
        text = (clone / "data" / folder / "README.md").read_text()
        assert "Source:" in text and "Licence:" in text, folder


def _code_strings(path: Path) -> list[str]:
    """The string constants of a Python file that are not docstrings (what code can open)."""
    import ast

    tree = ast.parse(path.read_text(errors="replace"))
    docs = {
        id(n.body[0].value)
        for n in ast.walk(tree)
        if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
        and n.body
        and isinstance(n.body[0], ast.Expr)
        and isinstance(n.body[0].value, ast.Constant)
    }
    return [
        n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs
    ]


def test_no_tracked_file_reads_from_a_sibling_folder():
    files = subprocess.run(
        ["git", "ls-files", "*.py", "*.toml", "Makefile", ".ci/*"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    hits = []
    for f in files:
        if f == "tests/test_stands_alone.py":
            continue
        if f.endswith(".py"):
            if any(
                "shared/data" in s or "../shared" in s or s == "shared"
                for s in _code_strings(ROOT / f)
            ):
                hits.append(f)
        elif "shared/data" in (ROOT / f).read_text(errors="replace"):
            hits.append(f)
    assert hits == []


def test_no_tracked_document_points_outside_the_repository():
    """A relative path in a Markdown file that climbs out of the repository (``../../x``), or
    the sibling data folder, names what a clone does not have."""
    import re

    files = subprocess.run(
        ["git", "ls-files", "*.md"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    climb = re.compile(r"(?<![.\w])((?:\.\./)+)")
    hits = []
    for f in files:
        text = (ROOT / f).read_text(errors="replace")
        for m in climb.finditer(text):
            target = ((ROOT / f).parent / m.group(1)).resolve()
            if target != ROOT and ROOT not in target.parents:
                hits.append(f"{f}: {text[m.start() : m.start() + 60].splitlines()[0]}")
        if "shared/data" in text:
            hits.append(f"{f}: shared/data")
    assert hits == []
