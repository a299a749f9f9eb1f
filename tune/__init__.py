"""The tuner: python -m tune.optimize (not built yet: issue 5)."""
