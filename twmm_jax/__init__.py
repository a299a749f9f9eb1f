"""twmm-jax: a differentiable, batched MJX simulator of Nozaki & Murakami's (2009) two-wheels
driven mobile manipulator, for tuning its controller."""
from twmm_jax import precision  # noqa: F401  (first: it sets XLA_FLAGS before JAX starts)
from twmm_jax import kinematics
from twmm_jax.robot import Robot, Sensors, Truth, load, sense, truth

__version__ = "0.1.0"
__all__ = ["Robot", "Sensors", "Truth", "kinematics", "load", "sense", "truth", "__version__"]
