"""Planning: what a method knows and decides at one instant.

``perception`` turns a world state into a planner's input (the same sensor for every method), ``path`` is
the ego's reference path, ``optimizer`` the shared CasADi/OSQP speed optimizer, and ``methods`` the
registered planners (NOAP, O-Risk, SRQ-P, OPBP, Ours, the full-observability bound, ...).
"""
