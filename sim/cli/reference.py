"""The CLI reference, ``docs/cli.md``, written from the ``riskmap`` parser itself.

``python -m sim.cli.reference > docs/cli.md`` regenerates it; ``tests/sim/test_cli_reference.py`` fails when
the file is not what this module gives now, so a new command or option is never missing from the docs.

The text is built from the parser's actions, not from argparse's own help output, so that it is the same
on every Python version and terminal width.
"""

from __future__ import annotations

import argparse
import sys
import textwrap

REGENERATE = "python -m sim.cli.reference > docs/cli.md"
"""The command that rewrites the reference (the test's failure message names it)."""

WIDTH = 100
"""Characters per line in the argument blocks."""


def _metavar(action: argparse.Action) -> str:
    """``M``, ``[M]``, ``M [M ...]``, ... for an action's values, as argparse's usage shows them."""
    if action.choices is not None and action.metavar is None:
        name = "{" + ",".join(str(c) for c in action.choices) + "}"
    elif action.metavar is not None:
        name = str(action.metavar) if not isinstance(action.metavar, tuple) else " ".join(action.metavar)
    else:
        name = action.dest.upper() if action.option_strings else action.dest
    nargs = action.nargs
    if nargs == 0:
        return ""
    if nargs is None:
        return name
    if nargs == argparse.OPTIONAL:
        return f"[{name}]"
    if nargs == argparse.ZERO_OR_MORE:
        return f"[{name} ...]"
    if nargs == argparse.ONE_OR_MORE:
        return f"{name} [{name} ...]"
    if nargs == argparse.REMAINDER:
        return "..."
    if isinstance(nargs, int):
        return " ".join([name] * nargs)
    return name


def _help(action: argparse.Action, prog: str) -> str:
    """The action's help with argparse's ``%(...)s`` fields filled in."""
    text = action.help or ""
    params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
    params["prog"] = prog
    if action.choices is not None:
        params["choices"] = ", ".join(str(c) for c in action.choices)
    return " ".join((text % params).split())


def _arguments(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.help is not argparse.SUPPRESS
            and not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)]


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """(name, one-line help, parser) of each subcommand, in the order they were added, aliases left out."""
    out: list[tuple[str, str, argparse.ArgumentParser]] = []
    for action in parser._actions:
        if not isinstance(action, argparse._SubParsersAction):
            continue
        helps = {a.dest: _help(a, parser.prog) for a in action._choices_actions}
        seen: set[int] = set()
        for name, sub in action.choices.items():
            if id(sub) not in seen:
                seen.add(id(sub))
                out.append((name, helps.get(name, ""), sub))
    return out


def _usage(prog: str, parser: argparse.ArgumentParser) -> str:
    parts = []
    for action in _arguments(parser):
        metavar = _metavar(action)
        if action.option_strings:
            part = " ".join(filter(None, (action.option_strings[0], metavar)))
            parts.append(part if action.required else f"[{part}]")
        else:
            parts.append(metavar)
    if _subcommands(parser):
        parts.append("COMMAND ...")
    lines = [prog]
    for part in parts:  # an argument is never split over two lines
        if len(lines[-1]) + 1 + len(part) > WIDTH and lines[-1].strip():
            lines.append(" " * len(prog))
        lines[-1] += " " + part
    return "\n".join(lines)


def _argument_lines(prog: str, action: argparse.Action) -> list[str]:
    names = ", ".join(action.option_strings) if action.option_strings else ""
    head = " ".join(filter(None, (names, _metavar(action))))
    text = _help(action, prog)
    if action.required and action.option_strings:
        text = (text + " " if text else "") + "(required)"
    lines = [head]
    if text:
        lines += textwrap.wrap(text, WIDTH, initial_indent="    ", subsequent_indent="    ",
                               break_on_hyphens=False, break_long_words=False)
    return lines


def _escape(text: str) -> str:
    """Markdown-safe prose: ``<...>`` would read as an HTML tag, ``*`` as emphasis."""
    return text.replace("\\", "\\\\").replace("<", "\\<").replace(">", "\\>").replace("*", "\\*")


def _section(prog: str, summary: str, parser: argparse.ArgumentParser, depth: int) -> list[str]:
    lines = [f"{'#' * min(depth, 4)} `{prog}`", ""]
    about = summary or " ".join((parser.description or "").split())
    if about:
        lines += [_escape(about), ""]
    block = [_usage(prog, parser)]
    arguments = _arguments(parser)
    if arguments:
        block.append("")
        for action in arguments:
            block += _argument_lines(prog, action)
    subcommands = _subcommands(parser)
    if subcommands:
        block += ["", "commands:"]
        for name, text, _ in subcommands:
            block += textwrap.wrap(f"{name}: {text}" if text else name, WIDTH, initial_indent="  ",
                                   subsequent_indent="      ", break_on_hyphens=False, break_long_words=False)
    if parser.epilog:
        block += ["", *parser.epilog.splitlines()]
    lines += ["```text", *block, "```", ""]
    for name, text, sub in subcommands:
        lines += _section(f"{prog} {name}", text, sub, depth + 1)
    return lines


def cli_reference(parser: argparse.ArgumentParser | None = None) -> str:
    """The markdown of ``docs/cli.md``: every command and subcommand with its arguments and their help."""
    if parser is None:
        from sim.cli.main import build_parser

        parser = build_parser()
    head = [
        "# CLI reference",
        "",
        f"Generated from the `riskmap` parser by `{REGENERATE}`; do not edit by hand",
        "(`tests/sim/test_cli_reference.py` fails when this file is out of date). `riskmap COMMAND --help`",
        "prints the same text.",
        "",
    ]
    return "\n".join(head + _section(parser.prog, "", parser, 2)).rstrip("\n") + "\n"


if __name__ == "__main__":
    sys.stdout.write(cli_reference())
