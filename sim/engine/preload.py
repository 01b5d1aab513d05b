"""Imported by a worker pool's forkserver: everything an episode needs, loaded once (``sim.engine.worker_modules``)."""

from sim.engine.worker_modules import load

load()
