"""Simulation, in four layers: the SUMO side shared by the scene corpus and the closed loop (``sim.sumo``,
``sim.traffic``) and planning (``sim.planning``); the run's config (``sim.config``) and the protocols with
their one episode loop (``sim.protocols``); running many episodes and building scene corpora
(``sim.engine``, ``sim.corpus``, ``sim.corpora``); the command line (``sim.cli``), the benchmarks and the
animations. docs/concepts.md draws the whole house."""
