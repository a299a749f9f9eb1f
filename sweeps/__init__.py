"""The sweep command: python -m sweeps (not built yet: issue 6)."""
