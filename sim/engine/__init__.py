"""The engine: running many episodes. ``runner`` turns (scene, protocol, method, seed, config) into result rows,
``executor`` schedules tasks on local processes (``ray``: on a Ray cluster), ``sweep`` runs grids of
configs resumably, and ``overlap`` counts evaluation scenes a shipped model has seen.
"""
