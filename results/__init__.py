"""What we learned: episode records, metrics, the Parquet store, tables and plots.

``results.load(run_dir)`` returns a run's episode rows as a pandas DataFrame.
"""

from results.store import is_sweep, load, load_steps, load_sweep

__all__ = ["is_sweep", "load", "load_steps", "load_sweep"]
