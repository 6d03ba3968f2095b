"""Finite differences for the tests' derivative checks."""

from __future__ import annotations

import numpy as np


def fd(fun, x: np.ndarray, step: float) -> list:
    """Central differences of fun with respect to each entry of x (runs first): one array per
    entry of x[0], in C order, (fun(x + step e) - fun(x - step e)) / (2 step) with e that entry
    in every run."""
    out = []
    for idx in np.ndindex(x.shape[1:]):
        d = np.zeros_like(x)
        d[(slice(None), *idx)] = step
        out.append((fun(x + d) - fun(x - d)) / (2 * step))
    return out
