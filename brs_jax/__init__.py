"""brs-jax: the BEHAVIOR Robot Suite (WB-VIMA, the simulated Galaxea R1, JoyLo) in JAX."""

__version__ = "0.1.0"
