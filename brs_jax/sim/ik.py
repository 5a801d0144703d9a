"""Whole-body differential inverse kinematics in JAX, on MJX data (the experts' motion generator).

One damped-least-squares step over a chosen set of DoFs, for any number of site targets (position and/or
orientation), with a posture term in the task null space. Pure and vmappable; no host callbacks.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx


@dataclasses.dataclass(frozen=True)
class SiteTarget:
    """Where a site should go. ``rot`` is a full rotation (3, 3), or ``axis`` aligns the site's z-axis only."""

    site: int
    pos: jax.Array | None = None  # (3,) world frame
    rot: jax.Array | None = None  # (3, 3)
    axis: jax.Array | None = None  # (3,) desired direction of the site's z-axis
    pos_weight: float = 1.0
    rot_weight: float = 0.5


def site_jacobian(m: mjx.Model, d: mjx.Data, site: int) -> tuple[jax.Array, jax.Array]:
    """(3, nv) translational and rotational Jacobians of a site (uses the kinematics already in ``d``)."""
    body = int(np.asarray(m.site_bodyid)[site])
    jacp, jacr = mjx.jac(m, d, d.site_xpos[site], body)
    return jacp.T, jacr.T


def orientation_error(r: jax.Array, r_des: jax.Array) -> jax.Array:
    """Small-angle rotation (world frame) that takes ``r`` to ``r_des``."""
    return 0.5 * jnp.sum(jnp.cross(r.T, r_des.T), axis=0)


def ik_step(
    m: mjx.Model,
    d: mjx.Data,
    targets: tuple[SiteTarget, ...],
    dofs: np.ndarray,
    *,
    posture: jax.Array | None = None,
    posture_gain: float = 0.1,
    damping: float = 0.05,
    max_step: float = 0.1,
) -> jax.Array:
    """Joint-space step (len(dofs),) that moves the targets' sites toward their goals.

    ``dofs`` index both qpos and qvel (hinge/slide joints only). ``posture`` (len(dofs),) is pulled toward in
    the null space of the site tasks. The step is scaled so no joint moves more than ``max_step`` rad.
    """
    rows, errs = [], []
    for t in targets:
        jacp, jacr = site_jacobian(m, d, t.site)
        r = d.site_xmat[t.site].reshape(3, 3)
        if t.pos is not None:
            rows.append(t.pos_weight * jacp[:, dofs])
            errs.append(t.pos_weight * (t.pos - d.site_xpos[t.site]))
        if t.rot is not None:
            rows.append(t.rot_weight * jacr[:, dofs])
            errs.append(t.rot_weight * orientation_error(r, t.rot))
        elif t.axis is not None:
            rows.append(t.rot_weight * jacr[:, dofs])
            errs.append(t.rot_weight * jnp.cross(r[:, 2], t.axis))
    jac = jnp.concatenate(rows, axis=0)
    err = jnp.concatenate(errs, axis=0)
    k = jac.shape[0]
    pinv = jac.T @ jnp.linalg.solve(jac @ jac.T + damping**2 * jnp.eye(k), jnp.eye(k))
    dq = pinv @ err
    if posture is not None:
        q = d.qpos[dofs]
        null = jnp.eye(len(dofs)) - pinv @ jac
        dq = dq + null @ (posture_gain * (posture - q))
    scale = jnp.minimum(1.0, max_step / (jnp.max(jnp.abs(dq)) + 1e-9))
    return dq * scale
