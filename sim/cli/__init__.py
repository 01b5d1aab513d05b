"""The ``riskmap`` command line: ``main`` parses and routes (``sim.cli.main``); the command groups are
``scenes``, ``runs``, ``learning``, ``reports``, ``generation``, ``sweep`` and ``bench``, each with its
arguments beside its handlers; what they share is in ``sim.cli.common``."""

from sim.cli.common import EXIT_ERROR, EXIT_OK, EXIT_USAGE
from sim.cli.main import build_parser, main

__all__ = ["EXIT_ERROR", "EXIT_OK", "EXIT_USAGE", "build_parser", "main"]
