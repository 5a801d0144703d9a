"""brs-jax-client: the robot side of brs-jax's policy server — numpy, msgpack and websockets, no JAX.

* :mod:`brs_jax_client.protocol` — the wire format (msgpack maps, arrays as raw little-endian buffers).
* :mod:`brs_jax_client.client` — :class:`~brs_jax_client.client.PolicyClient` (synchronous, reconnecting)
  and :class:`~brs_jax_client.client.AsyncChunkRunner` (10 Hz chunk execution with latency compensation).
* :mod:`brs_jax_client.rate` — the drift-free fixed-rate loop both use.

Install on the robot computer with ``pip install packages/brs-jax-client`` from a brs-jax checkout.
"""

__version__ = "0.1.0"
