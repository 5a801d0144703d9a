"""The thin hardware process: JoyLo (Dynamixel), Joy-Cons, the R1 interface (simulated or real over rosbridge),
the recorder and ``python -m brs_jax.hw.teleop``.

Nothing here imports JAX; the simulated R1 backend imports MuJoCo only when it is built.
"""
