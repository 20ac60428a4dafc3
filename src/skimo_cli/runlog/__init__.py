"""Run directories, metrics and (later) MCAP logs: everything a run writes to disk."""
