"""Applications: the command line (`cli`, `foxhunt ...` and `python -m foxhunt`; one module per
command in `commands`, their shared options in `arguments`) and Monte Carlo sweeps on Dask
(`sweep`)."""

__all__ = ["arguments", "cli", "commands", "sweep"]
