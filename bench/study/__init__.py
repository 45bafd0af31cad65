"""Studies at scale: a study file's points (sweeps, Monte Carlo, tuning trials) run as ``bench sim`` runs
on a process pool or a Dask cluster, into one Parquet table."""
