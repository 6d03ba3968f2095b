"""foxhunt.closed_forms: the 2x2 closed forms shared by the numpy path and the compiled loop.

The numpy path calls them on arrays, the compiled loop (sim.fastloop) on floats; both must
give the same bits, entry by entry. (The compiled loop's metrics against numpy's are checked in
tests/test_fastloop.py, to 1e-9: libm's sin/cos/atan2 round differently from numpy's.)
"""

from __future__ import annotations

import inspect

import numpy as np

from foxhunt import closed_forms


def test_functions_lists_every_function():
    public = {
        name
        for name, fn in inspect.getmembers(closed_forms, inspect.isfunction)
        if fn.__module__ == closed_forms.__name__ and not name.startswith("_")
    }
    assert public == {fn.__name__ for fn in closed_forms.FUNCTIONS}, (
        "add new functions to closed_forms.FUNCTIONS (numba needs them)"
    )


def test_floats_and_arrays_give_the_same_bits():
    rng = np.random.default_rng(1)
    for fn in closed_forms.FUNCTIONS:
        n = len(inspect.signature(fn).parameters)
        args = rng.normal(0.0, 1.0, (n, 50)) * 10.0 ** rng.integers(-3, 4, (n, 1))
        on_arrays = fn(*args)
        on_arrays = on_arrays if isinstance(on_arrays, tuple) else (on_arrays,)
        for j in range(args.shape[1]):
            on_floats = fn(*(float(a) for a in args[:, j]))
            on_floats = on_floats if isinstance(on_floats, tuple) else (on_floats,)
            for x, y in zip(on_floats, on_arrays):
                assert np.array_equal(x, y[j], equal_nan=True), fn.__name__
