"""The README tells the truth: its tutorial runs as written, says what each step costs, and its two set-up
commands are the main job and CI's test command.

The tutorial is the fenced ``bash`` block(s) between ``<!-- tutorial:start -->`` and ``<!-- tutorial:end -->``.
Each command line runs in a temporary directory, with ``riskmap`` and ``python`` of this environment and this
checkout's code, and must exit 0. The block stays small enough for the default suite (about 70 s on a shared
2-core machine); a tutorial that needs more should get smaller, not this test slower.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
START, END = "<!-- tutorial:start -->", "<!-- tutorial:end -->"
COST = re.compile(r"^# ~?\d+(\.\d+)? (s|min)\b")  # a comment line that opens with the step's measured cost


def _bash_blocks(text: str) -> list[str]:
    return re.findall(r"^```bash\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)


def tutorial_steps(text: str) -> list[tuple[str, str]]:
    """(cost comment, command) of each tutorial command, in order; a command's comment is the line above it."""
    if text.count(START) != 1 or text.count(END) != 1:
        raise AssertionError(f"README.md: expected one {START} and one {END} marker")
    section = text[text.index(START) + len(START):text.index(END)]
    steps, comment = [], ""
    for block in _bash_blocks(section):
        for line in block.splitlines():
            line = line.strip()
            if line.startswith("#"):
                comment = line
            elif line:
                steps.append((comment, line))
                comment = ""
    return steps


def test_every_tutorial_command_says_what_it_costs():
    steps = tutorial_steps(README.read_text())
    assert steps, "README.md: the tutorial holds no command"
    for comment, command in steps:
        assert COST.match(comment), f"README tutorial: {command!r} needs a '# <N> s: ...' cost line above it"
        assert shlex.split(command)[0] in ("riskmap", "python"), command


def _tool_dir(tmp_path: Path) -> Path:
    """A bin directory whose ``riskmap`` and ``python`` are this interpreter's (the venv's own ``riskmap`` where
    it is installed beside it)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    installed = Path(sys.executable).with_name("riskmap")
    tools = {"python": f'"{sys.executable}"',  # a script, not a link: a linked venv python loses its venv
             "riskmap": f'"{installed}"' if installed.is_file() else f'"{sys.executable}" -m sim.cli'}
    for name, target in tools.items():
        (bin_dir / name).write_text(f'#!/bin/sh\nexec {target} "$@"\n')
        (bin_dir / name).chmod(0o755)
    return bin_dir


@pytest.mark.sumo
@pytest.mark.torch
def test_the_tutorial_runs_as_written(tmp_path):
    steps = tutorial_steps(README.read_text())
    work = tmp_path / "work"
    work.mkdir()
    env = dict(os.environ)
    env["PATH"] = f"{_tool_dir(tmp_path)}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(ROOT), env.get("PYTHONPATH"))))  # this checkout's code
    env.setdefault("RISKMAP_CACHE_DIR", str(tmp_path / "cache"))
    env.pop("COLUMNS", None)
    spent = []
    for _, command in steps:
        start = time.perf_counter()
        done = subprocess.run(["bash", "-c", command], cwd=work, env=env, capture_output=True, text=True,
                              timeout=600)
        spent.append(f"{time.perf_counter() - start:5.1f} s  {command[:90]}")
        assert done.returncode == 0, (f"README tutorial step failed (exit {done.returncode}): {command}\n"
                                      f"stdout:\n{done.stdout[-3000:]}\nstderr:\n{done.stderr[-3000:]}")
    sys.stderr.write("README tutorial:\n" + "\n".join(spent) + "\n")
    assert (work / "runs" / "tutorial" / "open" / "report.html").is_file()
    assert (work / "runs" / "tutorial" / "left_turn.gif").stat().st_size > 0


def test_the_two_setup_commands_are_the_main_job_and_the_ci_test_command():
    commands = [b.strip() for b in _bash_blocks(README.read_text()) if b.strip().startswith("python3 -m venv")]
    assert len(commands) == 2, commands
    main_job, tests = commands
    assert main_job == ('python3 -m venv .venv && .venv/bin/pip install -c requirements.lock -e ".[dev]" '
                        "&& .venv/bin/riskmap sweep")
    ci = (ROOT / ".ci" / "run").read_text()
    install = re.search(r'-c requirements\.lock -e "[^"]+"', tests)
    assert install and install.group(0) in ci, "the README's test command installs what .ci/run installs"
    assert tests.endswith("&& .venv/bin/pytest") and re.search(r"^\.venv/bin/pytest$", ci, re.MULTILINE)


def _anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def test_every_link_between_the_readme_and_the_docs_resolves():
    pages = [README, *sorted((ROOT / "docs").glob("*.md"))]
    for page in pages:
        text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.MULTILINE | re.DOTALL)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            linked = (page.parent / path).resolve() if path else page
            assert linked.is_file(), f"{page.relative_to(ROOT)}: link to a missing file {target}"
            if anchor:
                headings = re.findall(r"^#+ (.*)$", linked.read_text(), flags=re.MULTILINE)
                assert anchor in {_anchor(h) for h in headings}, f"{page.relative_to(ROOT)}: no heading #{anchor}"
