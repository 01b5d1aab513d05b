"""requirements.lock pins every package pyproject.toml asks for, and this environment has the locked versions.

The README's commands and CI install with ``-c requirements.lock``; a package added to ``pyproject.toml``
without regenerating the lock (``.ci/lock``) would install at whatever version the day's index offers.
"""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"


def _pins() -> dict[str, Version]:
    pins = {}
    for number, line in enumerate(LOCK.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        requirement = Requirement(line)
        specs = list(requirement.specifier)
        if len(specs) != 1 or specs[0].operator != "==" or "*" in specs[0].version:
            raise AssertionError(f"{LOCK}:{number}: {line!r} is not an exact '==' pin")
        pins[canonicalize_name(requirement.name)] = Version(specs[0].version)
    return pins


def _requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project.get("optional-dependencies", {})
    wanted = [Requirement(r) for r in [*project["dependencies"], *(r for group in extras.values() for r in group)]]
    return [r for r in wanted if canonicalize_name(r.name) != "riskmap"]  # dev names the project's own extras


def test_lock_pins_every_requirement_within_its_range() -> None:
    pins = _pins()
    problems = []
    for requirement in _requirements():
        name = canonicalize_name(requirement.name)
        if name not in pins:
            problems.append(f"{requirement}: not in requirements.lock")
        elif not requirement.specifier.contains(pins[name], prereleases=True):
            problems.append(f"{requirement}: locked at {pins[name]}, outside the range")
    assert not problems, "requirements.lock is stale (regenerate it with .ci/lock):\n" + "\n".join(problems)


def test_installed_versions_are_the_locked_ones() -> None:
    mismatched = []
    for name, pinned in _pins().items():
        try:
            installed = Version(importlib.metadata.version(name))
        except importlib.metadata.PackageNotFoundError:
            continue  # an extra not installed here (e.g. ray)
        if Version(installed.public) != pinned:  # torch 2.13.0+cpu satisfies torch==2.13.0
            mismatched.append(f"{name}: installed {installed}, locked {pinned}")
    assert not mismatched, ("this environment is not the one CI tests; reinstall with "
                            "pip install -c requirements.lock -e \".[dev,ray]\":\n" + "\n".join(mismatched))
