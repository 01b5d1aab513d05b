"""docs/cli.md is the CLI reference the parser gives now (``sim.cli.reference``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sim.cli.main import build_parser
from sim.cli.reference import REGENERATE, cli_reference

DOCS_CLI = Path(__file__).resolve().parents[2] / "docs" / "cli.md"


def test_docs_cli_md_is_what_the_generator_gives_now():
    expected = cli_reference()
    actual = DOCS_CLI.read_text() if DOCS_CLI.is_file() else ""
    assert actual == expected, (f"docs/cli.md is not the CLI reference of the parser as it is now (a command or "
                                f"option was added, changed or removed): regenerate it with `{REGENERATE}` "
                                f"and commit it")


def test_the_reference_holds_every_command_and_every_option():
    text = cli_reference()

    def walk(parser: argparse.ArgumentParser, prog: str) -> None:
        assert f"`{prog}`" in text, prog
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, f"{prog} {name}")
            elif action.help is not argparse.SUPPRESS:
                for flag in action.option_strings:
                    assert flag in text, (prog, flag)

    walk(build_parser(), "riskmap")


def test_the_reference_renders_nargs_choices_and_required_as_usage_does():
    parser = argparse.ArgumentParser(prog="tool", description="a tool")
    parser.add_argument("paths", nargs="+", metavar="PATH", help="inputs <one or more>")
    parser.add_argument("--mode", choices=["a", "b"], required=True, help="100 %% %(choices)s")
    parser.add_argument("--hazard", nargs="*", metavar="PROTOCOL")
    parser.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.add_parser("tune", aliases=["t"], help="keep 90 %% of the progress").add_argument("--grid", nargs=2)
    text = cli_reference(parser)
    assert "tool PATH [PATH ...] --mode {a,b} [--hazard [PROTOCOL ...]] COMMAND ...\n" in text
    assert "    100 % a, b (required)\n" in text
    assert "--quiet" not in text
    assert "  tune: keep 90 % of the progress\n" in text and "### `tool tune`" in text and "`tool t`" not in text
    assert "tool tune [--grid GRID GRID]\n" in text
