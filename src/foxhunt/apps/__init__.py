"""Applications: the command line and Dask sweeps."""
