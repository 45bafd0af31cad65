"""EMA Bench, the application: CLI, run orchestration, analysis (metrics) and reports."""

__version__ = "0.1.0"
