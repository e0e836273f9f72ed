"""The README's examples stay true: its TOML configs (and the docs') load, and the commands it names exist."""

import re
from pathlib import Path

from ltfed.cli import build_parser
from ltfed.config import load_config
from ltfed.run.config import RunConfig

README = Path(__file__).resolve().parents[1] / "README.md"
DOCS = README.parent / "docs"


def test_the_readme_toml_example_is_a_valid_run_config(tmp_path):
    block = re.search(r"```toml\n(.*?)```", README.read_text(), re.S).group(1)
    path = tmp_path / "run.toml"
    path.write_text(block)
    run = load_config(RunConfig, path)
    assert run.model.fusion.joint_dim == 1024 and run.train.optimizer == "rmsprop"


def test_every_toml_config_in_the_docs_is_a_valid_run_config(tmp_path):
    """The ```toml blocks and the `<<'TOML'` here-documents of docs/*.md: a renamed key fails here."""
    blocks = [(page.name, block) for page in sorted(DOCS.glob("*.md"))
              for block in re.findall(r"```toml\n(.*?)```|<<'TOML'\n(.*?)\nTOML\n", page.read_text(), re.S)]
    assert len(blocks) >= 2
    for i, (page, (fenced, heredoc)) in enumerate(blocks):
        path = tmp_path / f"{i}.toml"
        path.write_text(fenced or heredoc)
        load_config(RunConfig, path)  # a ConfigError names the page's bad key


def test_every_ltfed_subcommand_in_the_readme_exists():
    shell = "\n".join(re.findall(r"```bash\n(.*?)```", README.read_text(), re.S))
    named = set(re.findall(r"^ltfed (\w+)", shell, re.M))
    subcommands = set(build_parser()._subparsers._group_actions[0].choices)
    assert named and named <= subcommands, named - subcommands
