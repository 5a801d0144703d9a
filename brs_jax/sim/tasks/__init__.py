"""One module per simulated task; registered in ``brs_jax.mjx_env.TASKS``."""
