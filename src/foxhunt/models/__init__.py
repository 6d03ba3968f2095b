"""Measurement models: what the sensors measure of the emitter, its Jacobian and noise (`base`);
the TDOA model of SPEC section 1 (`tdoa`); TDOA with range-dependent noise and UAV position
errors projected into R (`noisy_tdoa`)."""

from foxhunt.models.base import Linearization, MeasurementModel
from foxhunt.models.noisy_tdoa import NoisyTdoaModel
from foxhunt.models.tdoa import SPEED_OF_LIGHT, TdoaModel

__all__ = ["SPEED_OF_LIGHT", "Linearization", "MeasurementModel", "NoisyTdoaModel", "TdoaModel"]
