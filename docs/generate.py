"""Generate the reference pages of the docs from the code: every configuration key (from the config dataclasses:
type, default, meaning from the field's comment, valid values from the checks in `__post_init__`) and every
command-line subcommand (from argparse).

    python docs/generate.py          # write docs/reference/config.md and docs/reference/cli.md
    python docs/generate.py --check  # exit 1, naming the page, when a written page is not what the code says

`tests/test_docs.py` runs the check, so a page cannot go stale.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import io
import sys
import textwrap
import tokenize
import typing
from pathlib import Path
from typing import Any

DOCS = Path(__file__).resolve().parent
PAGES = {"reference/config.md", "reference/cli.md"}

# ------------------------------------------------------------------------------------------ configuration


def _field_comments(cls: type) -> dict[str, str]:
    """field name -> its comment in the class body: the one on its line, else the comment lines right above it."""
    source = textwrap.dedent(inspect.getsource(cls))
    comments: dict[int, str] = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string.lstrip("#").strip()
    lines = source.splitlines()
    result = {}
    for node in ast.parse(source).body[0].body:
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        above, line = [], node.lineno - 1
        while line >= 1 and line in comments and lines[line - 1].lstrip().startswith("#"):
            above.insert(0, comments[line])
            line -= 1
        trailing = [comments[n] for n in range(node.lineno, (node.end_lineno or node.lineno) + 1)
                    if n in comments and not lines[n - 1].lstrip().startswith("#")]
        # a comment on the field's line is its meaning; comment lines above it only where there is none (above
        # a commented field they often head a group of fields)
        result[node.target.id] = " ".join(trailing or above)
    for name, text in _docstring_fields(cls).items():  # the class docstring's "name: meaning" where no comment
        if not result.get(name):
            result[name] = text
    return result


def _docstring_fields(cls: type) -> dict[str, str]:
    """`name: meaning` entries of a class docstring (an entry goes on until the next entry or a blank line;
    `image_height/width: ...` names both fields)."""
    names = {f.name for f in dataclasses.fields(cls)}
    found: dict[str, str] = {}
    current: list[str] = []
    for line in (inspect.getdoc(cls) or "").splitlines():
        head = line.split(":", 1)[0].strip()
        first, *others = head.split("/")
        stem = first.rsplit("_", 1)[0] + "_" if others else ""
        keys = [first] + [stem + other for other in others]
        if ":" in line and keys[0] in names:
            current = [k for k in keys if k in names]
            for key in current:
                found[key] = line.split(":", 1)[1].strip()
        elif current and line.strip():
            for key in current:
                found[key] += " " + line.strip()
        else:
            current = []
    return found


def _literal(node: ast.AST, namespace: dict[str, Any]) -> Any:
    """A check's argument as a value: a literal, or a module-level name (a tuple of choices)."""
    try:
        return ast.literal_eval(node)
    except ValueError:
        return eval(compile(ast.Expression(node), "<check>", "eval"), namespace)  # names of the config's module


def _describe_check(function: str, args: list[Any], keywords: dict[str, Any]) -> str:
    if function == "check_choice":
        return "one of " + ", ".join(f"`{v}`" for v in args[0])
    if function == "check_at_least":
        note = f" {keywords['note']}" if keywords.get("note") else ""
        return f"≥ {args[0]}{note}"
    if function == "check_positive":
        return "> 0, finite"
    if function == "check_between":
        low, high = args[0], args[1]
        left = "[" if keywords.get("include_low", True) else "("
        right = "]" if keywords.get("include_high", False) else ")"
        return f"in {left}{low}, {high}{right}"
    return function


def _field_checks(cls: type) -> dict[str, list[str]]:
    """field name -> the valid values its `__post_init__` checks (the `ltfed.checks` calls that name it)."""
    method = cls.__dict__.get("__post_init__")
    if method is None:
        return {}
    namespace = vars(sys.modules[cls.__module__])
    tree = ast.parse(textwrap.dedent(inspect.getsource(method)))
    found: dict[str, list[str]] = {}

    def visit(node: ast.AST, loop: dict[str, list[str]]) -> None:
        if isinstance(node, ast.For) and isinstance(node.target, ast.Name):
            try:
                values = list(ast.literal_eval(node.iter))
            except ValueError:
                values = None
            inner = {**loop, node.target.id: values} if values is not None else loop
            for child in node.body:
                visit(child, inner)
            return
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id.startswith("check_") \
                and len(node.args) >= 2:
            fields = _fields_of_value(node.args[1], loop)
            try:
                args = [_literal(a, namespace) for a in node.args[2:]]
                keywords = {k.arg: _literal(k.value, namespace) for k in node.keywords if k.arg}
            except Exception:  # a computed bound: not described
                args = None
            if args is not None:
                for name in fields:
                    found.setdefault(name, []).append(_describe_check(node.func.id, args, keywords))
        for child in ast.iter_child_nodes(node):
            visit(child, loop)

    visit(tree, {})
    return found


def _fields_of_value(node: ast.AST, loop: dict[str, list[str]]) -> list[str]:
    """The field a check's value argument reads: self.x, or getattr(self, name) over a loop's names."""
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "self":
        return [node.attr]
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr" \
            and len(node.args) == 2 and isinstance(node.args[1], ast.Name):
        return list(loop.get(node.args[1].id, []))
    return []


def _type_name(annotation: Any) -> str:
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", repr(annotation))
    return text.replace("typing.", "")


def config_rows(cls: type, prefix: str = "") -> list[tuple[str, str, str, str, str]]:
    """(key, type, default, meaning, valid values) of every leaf of `cls`, sections in field order."""
    hints = typing.get_type_hints(cls)
    comments, checks = _field_comments(cls), _field_checks(cls)
    rows = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        kind = hints.get(f.name)
        if dataclasses.is_dataclass(kind):
            rows.extend(config_rows(kind, f"{key}."))
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        rows.append((key, _type_name(f.type), repr(default), comments.get(f.name, ""),
                     "; ".join(checks.get(f.name, []))))
    return rows


def config_page() -> str:
    from ltfed.run.config import RunConfig

    rows = config_rows(RunConfig)
    sections: dict[str, list] = {}
    for row in rows:
        sections.setdefault(row[0].split(".")[0] if "." in row[0] else "run", []).append(row)
    out = ["# Configuration reference", "",
           "Every key of a run's configuration (`ltfed.run.config.RunConfig`): a TOML file (`--config`), or `--set "
           "KEY=VALUE` on the command line. Generated from the config dataclasses by `python docs/generate.py`: "
           "the meaning is the field's comment, the valid values are what the config checks when it is built "
           "(a value outside them is refused in one line naming the key).", "",
           f"{len(rows)} keys.", ""]
    for section, members in sections.items():
        out += [f"## `{section}`", "", "| key | type | default | meaning | valid |", "|---|---|---|---|---|"]
        for key, kind, default, meaning, valid in members:
            cells = [f"`{key}`", f"`{kind}`", f"`{default}`", meaning, valid]
            out.append("| " + " | ".join(c.replace("|", "\\|").replace("\n", " ") for c in cells) + " |")
        out.append("")
    return "\n".join(out)

# ------------------------------------------------------------------------------------------ command line


def cli_page() -> str:
    from ltfed.cli import build_parser

    parser = build_parser()
    parser.prog = "ltfed"
    out = ["# Command-line reference", "",
           "Every `ltfed` subcommand and its options, as `ltfed SUBCOMMAND --help` prints them. Generated from the "
           "argument parser by `python docs/generate.py`.", ""]

    def walk(p: argparse.ArgumentParser, name: str, depth: int) -> None:
        help_text = p.format_help().replace("\n\n\n", "\n\n")
        out.extend([f"{'#' * depth} `{name}`", "", "```text", help_text.rstrip(), "```", ""])
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    walk(sub, f"{name} {sub_name}", min(depth + 1, 4))

    import os

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"  # one width wherever it is generated
    try:
        walk(parser, "ltfed", 2)
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    return "\n".join(out)


def pages() -> dict[str, str]:
    return {"reference/config.md": config_page(), "reference/cli.md": cli_page()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 on a stale page")
    args = parser.parse_args(argv)
    stale = []
    for name, text in pages().items():
        path = DOCS / name
        if args.check:
            if not path.is_file() or path.read_text(encoding="utf-8") != text:
                stale.append(name)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(".tmp")
        temporary.write_text(text, encoding="utf-8")
        temporary.replace(path)
    for name in stale:
        print(f"docs/{name} is stale: run python docs/generate.py", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
