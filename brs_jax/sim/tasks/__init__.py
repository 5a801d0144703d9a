"""One module per simulated task; registered in ``brs_jax.sim.registry.TASKS``."""
