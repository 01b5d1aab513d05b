"""The ``riskmap`` command line: ``main`` parses and routes (``sim.cli.main``); the scene-generation and
sweep command groups live in ``sim.cli.generation`` and ``sim.cli.sweep``, what they share in
``sim.cli.common``."""

from sim.cli.common import EXIT_ERROR, EXIT_OK, EXIT_USAGE
from sim.cli.main import build_parser, main

__all__ = ["EXIT_ERROR", "EXIT_OK", "EXIT_USAGE", "build_parser", "main"]
