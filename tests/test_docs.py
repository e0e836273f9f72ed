"""The README is a README and the docs are current: generated pages match the code, the site builds strictly,
and neither the README, the docs nor the source comments carry commit hashes or development history."""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def generator():
    spec = importlib.util.spec_from_file_location("docs_generate", ROOT / "docs" / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_generated_reference_pages_are_what_the_code_says():
    for name, text in generator().pages().items():
        written = (ROOT / "docs" / name).read_text(encoding="utf-8")
        assert written == text, f"docs/{name} is stale: run python docs/generate.py"


def test_the_configuration_reference_names_every_key_with_its_default_and_checks():
    from ltfed.run.config import RunConfig

    rows = {row[0]: row for row in generator().config_rows(RunConfig)}
    assert rows["train.dagger.label"][2] == "'command'" and "actuator" in rows["train.dagger.label"][4]
    assert rows["train.dagger.beta_decay"][4] == "in [0, 1]"  # check_between(..., 0, 1, include_high=True)
    assert rows["federation.monitor.model_selection"][4].startswith("one of `best_val`, `best_drive`")
    assert "two lanes" in rows["data.world.lane_width_m"][3]  # the field's own comment


def test_the_cli_reference_has_every_subcommand():
    from ltfed.cli import build_parser

    page = generator().cli_page()
    for name in build_parser()._subparsers._group_actions[0].choices:
        assert f"## `ltfed {name}`" in page or f"### `ltfed {name}`" in page, name


@pytest.mark.skipif(shutil.which("mkdocs") is None and importlib.util.find_spec("mkdocs") is None,
                    reason="mkdocs-material is not installed (pip install -e '.[docs]')")
def test_the_docs_site_builds_strictly_offline(tmp_path):
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True,
                          env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "site" / "reference" / "config" / "index.html").is_file()


def test_the_readme_is_short_and_starts_with_the_two_commands():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    first_block = re.search(r"```bash\n(.*?)```", text, re.S).group(1).splitlines()
    assert [line.split()[:2] for line in first_block] == [["make", "demo"], ["make", "test"]]
    assert "pip install" in text and "LICENSE" in text and "CITATION.cff" in text


HISTORY = re.compile(r"2-core VM|the path before|code path before|AMD host|last session|this session|fresh clone of "
                     r"[0-9a-f]{7}|since [0-9a-f]{7}", re.I)
# a commit hash: 7 to 40 hex digits with at least one letter and one digit, standing alone
HASH = re.compile(r"(?<![\w/.#-])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?![\w/.-])")


def _comments(path: Path) -> str:
    """A Python file's comments and docstrings (its prose), not its code."""
    import ast
    import io
    import tokenize

    source = path.read_text(encoding="utf-8")
    prose = [t.string for t in tokenize.generate_tokens(io.StringIO(source).readline) if t.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node)
            if doc:
                prose.append(doc)
    return "\n".join(prose)


def test_no_commit_hashes_or_development_history_in_the_readme_docs_or_source_comments():
    texts = {README: README.read_text(encoding="utf-8")}
    texts.update({p: p.read_text(encoding="utf-8") for p in (ROOT / "docs").rglob("*.md")})
    texts.update({p: _comments(p) for p in (ROOT / "src" / "ltfed").rglob("*.py")})
    found = []
    for path, text in texts.items():
        for pattern in (HISTORY, HASH):
            found += [f"{path.relative_to(ROOT)}: {m.group(0)!r}" for m in pattern.finditer(text)]
    assert not found, "\n".join(found)
