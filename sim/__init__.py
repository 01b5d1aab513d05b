"""Simulation: planning (``sim.planning``), the protocols and their one episode loop (``sim.protocols``),
running many episodes (``sim.engine``), the command line (``sim.cli``), and the SUMO side shared by the
scene corpus and the closed loop (``sim.sumo``, ``sim.traffic``, ``sim.corpus``, ``sim.corpora``).
The README's "Architecture" section draws the whole house."""
