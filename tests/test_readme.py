"""The README's examples stay true: its TOML config loads, and the commands it names exist."""

import re
from pathlib import Path

from ltfed.cli import build_parser
from ltfed.config import load_config
from ltfed.runs import RunConfig

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_toml_example_is_a_valid_run_config(tmp_path):
    block = re.search(r"```toml\n(.*?)```", README.read_text(), re.S).group(1)
    path = tmp_path / "run.toml"
    path.write_text(block)
    run = load_config(RunConfig, path)
    assert run.model.fusion.joint_dim == 1024 and run.train.optimizer == "rmsprop"


def test_every_ltfed_subcommand_in_the_readme_exists():
    shell = "\n".join(re.findall(r"```bash\n(.*?)```", README.read_text(), re.S))
    named = set(re.findall(r"^ltfed (\w+)", shell, re.M))
    subcommands = set(build_parser()._subparsers._group_actions[0].choices)
    assert named and named <= subcommands, named - subcommands
