"""The tuner: python -m tune.optimize (search), python -m tune.evaluate (the tuned gains against the
paper's on the paper's scenario, held-out partners and the range a user meets)."""
