"""Applications: the command line (`cli`, `foxhunt ...` and `python -m foxhunt`) and Monte Carlo
sweeps on Dask (`sweep`)."""

__all__ = ["cli", "sweep"]
