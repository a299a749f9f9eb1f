"""The sweep command: python -m sweeps run (a space of parameters into a Parquet dataset) and
python -m sweeps summarize (best rows, Pareto front, sensitivities)."""
