"""What we learned: episode records, metrics, the Parquet store, tables and plots.

``results.load(run_dir)`` returns a run's episode rows as a pandas DataFrame.
"""

from results.store import load, load_steps

__all__ = ["load", "load_steps"]
