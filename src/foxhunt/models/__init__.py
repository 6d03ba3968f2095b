"""Measurement models: what a sensor measures of the emitter, its Jacobian and noise."""
