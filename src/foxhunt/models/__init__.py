"""Measurement models: what the sensors measure of the emitter, its Jacobian and noise (`base`);
the TDOA model of SPEC section 1 (`tdoa`)."""

from foxhunt.models.base import Linearization, MeasurementModel
from foxhunt.models.tdoa import SPEED_OF_LIGHT, TdoaModel

__all__ = ["Linearization", "MeasurementModel", "SPEED_OF_LIGHT", "TdoaModel"]
