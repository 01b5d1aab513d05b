"""What we learned: episode records, metrics, the Parquet store, tables and plots.

``results.load(run_dir)`` returns a run's episode rows as a pandas DataFrame, ``results.load_sweep(dir)``
a sweep's, and ``results.report_frames(dir)`` every table of ``riskmap report DIR`` as DataFrames.
"""

from results.report import report_frames
from results.store import is_sweep, load, load_steps, load_sweep

__all__ = ["is_sweep", "load", "load_steps", "load_sweep", "report_frames"]
