"""Data shipped with foxhunt.

egm96-15.npz: NGA's EGM96 geoid on its 15-arc-minute grid (public domain), as GeographicLib's
egm96-15.pgm (MIT; 721 rows from 90 N to 90 S, 1440 columns from 0 E eastwards, value v ->
N = -108 + 0.003 v metres). Stored as `dlon` (int16, first differences along each row, the first
column relative to 32768) and `pgm_header` (the PGM file's header text), so the original file is
rebuilt exactly (tests/test_geoid.py checks its sha256). Read by foxhunt.geoid.
"""
