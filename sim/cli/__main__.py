"""``python -m sim.cli``: the ``riskmap`` command."""

import sys

from sim.cli.main import main

sys.exit(main())
