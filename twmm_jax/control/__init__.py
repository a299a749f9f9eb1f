"""The paper's control system as pure JAX functions."""
from twmm_jax.control import arm, base, observers
from twmm_jax.control.controller import Controller, ControllerState, Info, Plant, make, make_from_plant
from twmm_jax.control.params import BOUNDS, PAPER, TABLE_IV, Params, validate

__all__ = [
    "BOUNDS", "PAPER", "TABLE_IV", "Controller", "ControllerState", "Info", "Params", "Plant",
    "arm", "base", "make", "make_from_plant", "observers", "validate",
]
