"""Measurement models: what the sensors measure of the emitter, its Jacobian and noise (`base`);
the TDOA model of SPEC section 1 (`tdoa`); TDOA with range-dependent noise and UAV position
errors projected into R (`noisy_tdoa`); the planners' model with the emitter's height unknown
(`height_nuisance`); the transition models of the state over a time interval
and the state's layout, position first (`transition`). Every model class is registered by name
(`MEASUREMENT_MODELS`, `register_model`)."""

from foxhunt.models.base import MEASUREMENT_MODELS, Linearization, MeasurementModel, register_model
from foxhunt.models.height_nuisance import HeightNuisanceModel
from foxhunt.models.noisy_tdoa import NoisyTdoaModel
from foxhunt.models.tdoa import SPEED_OF_LIGHT, TdoaModel
from foxhunt.models.transition import (
    POSITION_MAPPING,
    ConstantVelocity,
    RandomWalk,
    TransitionModel,
    on_state,
    position,
    position_cov,
    velocity,
)

__all__ = [
    "MEASUREMENT_MODELS",
    "POSITION_MAPPING",
    "SPEED_OF_LIGHT",
    "ConstantVelocity",
    "HeightNuisanceModel",
    "Linearization",
    "MeasurementModel",
    "NoisyTdoaModel",
    "RandomWalk",
    "TdoaModel",
    "TransitionModel",
    "on_state",
    "position",
    "position_cov",
    "register_model",
    "velocity",
]
