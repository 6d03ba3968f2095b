"""The estimator protocol, its registry and the conventions every estimator keeps.

State conventions
-----------------
- An estimator's state is a NamedTuple whose first two fields are `mean` (M, n) and `cov`
  (M, n, n), the emitter's position [m] first (`foxhunt.models.transition.POSITION_MAPPING`;
  n = 2 for the static emitter, whose mean and covariance the planners and criteria use, `moments`). Every other
  ndarray field has the run axis first too, so a run's sub-state is `take_runs(state, idx)`
  and the gate can keep a run's old state with `select`.
- A tuple field holds one object per run (the particle filter's generators, which advance
  in place): `take_runs` takes its entries, `put_runs` and `select` leave it as it is (the
  objects are shared with the sub-state).
- Run m's result never depends on the other runs in the batch: no quantity is pooled over
  runs, and random numbers come from run m's own stream (`foxhunt.random_streams`).
- Functions are pure: an update returns a new state and never writes into its input.
- A state whose fields have a batch-dependent size beyond the run axis (the Gaussian-sum
  filter pads its components to the fullest run) has a method `align(other)` returning both
  states brought to one shape; `select` and `put_runs` call it.

The state moves between measurements by a transition model (`foxhunt.models.transition`),
which the prediction takes with the time interval dt; the measurement model reads the
position part of the state (`on_state`, applied to every registered update).

An estimator is five functions over such a state (`Estimator`), with a parameter class
(`params`) that is the single source of its `[estimator]` keys, their defaults and their
validation (the scenario builds its `[estimator]` table from these classes). Registering
one is one call of `register_estimator`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict

from foxhunt.estimators import gaussian
from foxhunt.models.base import MeasurementModel
from foxhunt.models.transition import TransitionModel, on_state, position, position_cov


class Update(NamedTuple):
    """Result of one measurement update (innovation and its covariance predicted before it)."""

    mean: np.ndarray  # (M, 2) [m]
    cov: np.ndarray  # (M, 2, 2) [m^2]
    innovation: np.ndarray  # (M, m) [m]
    innovation_cov: np.ndarray  # (M, m, m) [m^2]


class EstimatorParams(BaseModel):
    """Base of the per-estimator parameter classes: frozen, strict, unknown keys forbidden.

    A subclass's fields are `[estimator]` keys: type, default and bounds (pydantic `Field`)
    are declared there once, and each key's attribute docstring is its description (unit in
    brackets first, as in foxhunt.scenario). The scenario file validates them with these
    definitions; the scenario reference (docs/reference/scenario.md) is generated from them.
    """

    model_config = ConfigDict(
        extra="forbid", strict=True, allow_inf_nan=False, frozen=True, use_attribute_docstrings=True
    )


class NoParams(EstimatorParams):
    """An estimator without tuning keys (the EKF)."""


State = Any  # a NamedTuple with mean (M, 2) and cov (M, 2, 2) first (see the module doc)
InitFn = Callable[[np.ndarray, np.ndarray, np.ndarray, int, Any], State]
PredictFn = Callable[[State, TransitionModel, float, Any], State]
UpdateFn = Callable[[State, np.ndarray, np.ndarray, MeasurementModel, Any], tuple[State, Update]]
ResetFn = Callable[[State, Any, np.ndarray, np.ndarray, Any], State]


def no_extra_memory(params: Any) -> int:
    """memory_per_run of an estimator that holds only the mean and covariance [bytes]."""
    return 0


@dataclass(frozen=True)
class Estimator:
    """One registered estimator: pure batched functions over its state.

    init(prior_mean (n,), prior_cov (n, n), run_indices (M,), seed, params) -> state
    predict(state, transition, dt, params) -> state     over dt [s]: P^- = F P F^T + Q(dt) (P + Q(dt) static)
    update(state, z (M, m), s (M, N, 2), model, params) -> (state, Update)   model of the position part
    reset(state, idx, prior_mean, prior_cov, params) -> state     runs idx restart from the prior
    moments(state) -> (mean (M, 2), cov (M, 2, 2))
    params: the parameter class; memory_per_run(params) [bytes] sizes chunks of runs.
    """

    name: str
    init: InitFn
    predict: PredictFn
    update: UpdateFn
    reset: ResetFn
    params: type[EstimatorParams] = NoParams
    memory_per_run: Callable[[Any], int] = no_extra_memory

    @staticmethod
    def moments(state: State) -> tuple[np.ndarray, np.ndarray]:
        return state.mean, state.cov


@dataclass(frozen=True)
class PositionMarginal(Estimator):
    """An Estimator over [x, ...] (position first, more states after it: a velocity, GNSS biases) whose
    moments are the position's marginal, what the planners, the gate's checks and the metrics see."""

    @staticmethod
    def moments(state: State) -> tuple[np.ndarray, np.ndarray]:
        return position(state.mean), position_cov(state.cov)


def position_marginal(est: Estimator, ndim: int, **functions: Any) -> PositionMarginal:
    """`est` over ndim-D states with PositionMarginal's moments (and its init, predict, update or reset
    replaced by those given in `functions`); its memory per run scaled from a 2-D Gaussian's 6 doubles
    (mean, covariance) to ndim + ndim^2, plus the moments."""
    n = ndim

    def memory(params: Any) -> int:
        return est.memory_per_run(params) * (n + n * n) // 6 + 8 * (n + n * n)

    fns = {"init": est.init, "predict": est.predict, "update": est.update, "reset": est.reset, **functions}
    return PositionMarginal(est.name, params=est.params, memory_per_run=memory, **fns)


ESTIMATORS: dict[str, Estimator] = {}
DEFAULT_ESTIMATOR = "gsf"  # the scenario's, locate's and Estimation's default; "ekf" is the paper's EKF


def register_estimator(
    name: str,
    params: type[EstimatorParams] = NoParams,
    init: InitFn | None = None,
    predict: PredictFn | None = None,
    reset: ResetFn | None = None,
    memory_per_run: Callable[[Any], int] | None = None,
) -> Callable[[UpdateFn], UpdateFn]:
    """Register update(state, z, s, model, params) -> (state, Update) under `name`.

    init, predict and reset default to the Gaussian ones (the prior as given; the Kalman prediction).
    The update is given the measurement model over the state's dimension (`on_state`: the model
    itself for a 2-D state), so a model of the position serves any state.
    """

    def deco(update: UpdateFn) -> UpdateFn:
        def on_position(state, z, s, model, params):
            return update(state, z, s, on_state(model, state.mean.shape[-1]), params)

        ESTIMATORS[name] = Estimator(
            name,
            init or gaussian.gaussian_init,
            predict or gaussian.gaussian_predict,
            on_position,
            reset or gaussian.gaussian_reset,
            params,
            memory_per_run or no_extra_memory,
        )
        return update

    return deco


def get_estimator(name: str) -> Estimator:
    try:
        return ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; choose from {', '.join(ESTIMATORS)}") from None


def default_params(name: str) -> EstimatorParams:
    """The parameters of estimator `name` with every default."""
    return get_estimator(name).params()


def take_runs(state: State, idx: np.ndarray) -> State:
    """The sub-state of runs idx (tuple entries are shared, so drawing from a generator advances
    the original's)."""
    return type(state)(*[a[idx] if isinstance(a, np.ndarray) else tuple(a[i] for i in idx) for a in state])


def _aligned(a: State, b: State) -> tuple[State, State]:
    """a and b with their ragged fields brought to one shape, for states that have such fields
    (e.g. the Gaussian-sum filter's components, padded per batch): `a.align(b)`."""
    return a.align(b) if hasattr(a, "align") else (a, b)


def put_runs(state: State, idx: np.ndarray, sub: State) -> State:
    """A copy of `state` with runs idx replaced by `sub` (as from take_runs)."""
    state, sub = _aligned(state, sub)
    out = []
    for a, b in zip(state, sub):
        if isinstance(a, np.ndarray):
            a = a.copy()
            a[idx] = b
        out.append(a)
    return type(state)(*out)


def select(mask: np.ndarray, old: State, new: State) -> State:
    """Per run: `old` where mask (M,), else `new`; every array field of the state (run axis first)."""
    old, new = _aligned(old, new)
    out = []
    for a, b in zip(old, new):
        if isinstance(b, np.ndarray):
            out.append(np.where(mask.reshape(mask.shape + (1,) * (b.ndim - 1)), a, b))
        else:
            out.append(b)  # e.g. the generators: they advanced either way
    return type(new)(*out)
