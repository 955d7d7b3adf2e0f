"""Hertz contact with tangential history: LIGGGHTS 3.8 `gran model hertz tangential history`.

For a contact of body 1 with body 2 (a particle or a wall) with overlap dn > 0 (m), unit
normal n pointing from 2 to 1, and relative velocity of 1 against 2 at the contact point v (m/s):

    Sn = 2 E* sqrt(R* dn)      kn = 4/3 E* sqrt(R* dn)      (N/m)
    St = 8 G* sqrt(R* dn)      kt = St                       (N/m)
    gamma_n = -2 sqrt(5/6) beta sqrt(Sn m*)                  (kg/s, >= 0 since beta <= 0)
    gamma_t = -2 sqrt(5/6) beta sqrt(St m*)
    Fn = kn dn - gamma_n vn                                  (N, along n; may be < 0: no limitForce)

Tangential history xi (m), per contact:

    xi += vt dt;  xi -= (xi . n) n                   (projection onto the tangent plane, no rescaling)
    Ft = -kt xi
    if |Ft| > mu |Fn|:  Ft *= mu |Fn| / |Ft|;  xi = -Ft / kt          (sliding, no damping)
    else:               Ft -= gamma_t vt

The force on body 1 is Fn n + Ft. LIGGGHTS applies Ft at the lever arm c = R - dn/2 from the
centre, so the torque on body 1 is -c1 n x Ft (and -c2 n x Ft on a particle 2). Every detail here
was read from LIGGGHTS-PUBLIC 3.8 (normal_model_hertz.h, tangential_model_history.h,
surface_model_default.h) and is checked against LIGGGHTS's own runs in tests/.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import jax.numpy as jnp
import numpy as np

SQRT_FIVE_SIXTHS = float(np.sqrt(5.0 / 6.0))


def effective_youngs_modulus(E1, nu1, E2, nu2):
    """E* (Pa): 1/E* = (1 - nu1^2)/E1 + (1 - nu2^2)/E2."""
    return 1.0 / ((1.0 - nu1**2) / E1 + (1.0 - nu2**2) / E2)


def effective_shear_modulus(E1, nu1, E2, nu2):
    """G* (Pa): 1/G* = 2(2 - nu1)(1 + nu1)/E1 + 2(2 - nu2)(1 + nu2)/E2."""
    return 1.0 / (2.0 * (2.0 - nu1) * (1.0 + nu1) / E1 + 2.0 * (2.0 - nu2) * (1.0 + nu2) / E2)


def damping_beta(restitution):
    """beta = ln(e) / sqrt(ln(e)^2 + pi^2)  (dimensionless, <= 0; 0 for e = 1); traceable in e."""
    log_e = jnp.log(restitution)
    return log_e / jnp.sqrt(log_e**2 + np.pi**2)


class Contact(NamedTuple):
    """One or many contacts of body 1 with body 2, as a contact law sees them.

    overlap (...,) m; normal (..., 3) unit vector from body 2 to body 1; velocity (..., 3) of
    body 1 relative to body 2 at the contact point (m/s); radius R* (m) and mass m* (kg), the
    effective ones of the contact."""

    overlap: jnp.ndarray
    normal: jnp.ndarray
    velocity: jnp.ndarray
    radius: jnp.ndarray
    mass: jnp.ndarray


class ContactLaw(Protocol):
    """A contact law: the force on body 1 and the new per-contact state.

    `state_sizes` names the law's per-contact state fields and their trailing sizes; a run
    keeps them per listed pair (P, size) and per particle and wall (N, W, size), zero where no
    contact is open. `law(contact, state, material, dt)` returns (normal force (..., 3),
    tangential force (..., 3), new state {name: (..., size)}) for state {name: (..., size)}."""

    state_sizes: dict

    def __call__(self, contact: Contact, state: dict, material: Material, dt: float): ...


class Material(NamedTuple):
    """Effective properties of one kind of contact (arrays broadcast over contacts)."""

    youngs: jnp.ndarray  # E* (Pa)
    shear: jnp.ndarray  # G* (Pa)
    beta: jnp.ndarray  # damping ratio of the restitution coefficient (<= 0)
    friction: jnp.ndarray  # Coulomb coefficient mu


def _safe_sqrt(x):
    """sqrt(x) for x > 0, 0 elsewhere, with a finite derivative everywhere."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def dot(a, b):
    """a . b over the last axis (3): written out, so that it is summed in one order in every
    program (XLA may reorder a `jnp.sum` differently in a batched one)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _dot(a, b):
    return dot(a, b)[..., None]


def hertz_history(overlap, normal, velocity, history, radius, mass, material, dt):
    """Force (N) on body 1 and the new tangential history (m) of one or many contacts.

    overlap: (...,) dn (m); contacts with dn <= 0 give zero force and zero history.
    normal: (..., 3) unit vector from body 2 to body 1.
    velocity: (..., 3) velocity of body 1 relative to body 2 at the contact point (m/s).
    history: (..., 3) tangential displacement xi carried from the last step (m).
    radius, mass: effective R* (m) and m* (kg) of the contact.
    material: `Material` of the contact; dt: time step (s).
    Returns (normal_force (...,3), tangential_force (...,3), new_history (...,3)).
    """
    touching = overlap > 0
    root = _safe_sqrt(radius * overlap)
    Sn = 2.0 * material.youngs * root
    St = 8.0 * material.shear * root
    kn = 2.0 / 3.0 * Sn
    kt = St
    gamma_n = -2.0 * SQRT_FIVE_SIXTHS * material.beta * _safe_sqrt(Sn * mass)
    gamma_t = -2.0 * SQRT_FIVE_SIXTHS * material.beta * _safe_sqrt(St * mass)

    vn = _dot(velocity, normal)
    vt = velocity - vn * normal
    Fn = kn * overlap - gamma_n * vn[..., 0]

    xi = history + vt * dt
    xi = xi - _dot(xi, normal) * normal
    Ft = -kt[..., None] * xi
    Ft_elastic = kt * _safe_sqrt(dot(xi, xi))  # xi = 0 in padding slots: no NaN in grad
    Ft_coulomb = material.friction * jnp.abs(Fn)
    sliding = Ft_elastic > Ft_coulomb
    ratio = Ft_coulomb / jnp.where(sliding, Ft_elastic, 1.0)
    Ft = jnp.where(sliding[..., None], Ft * ratio[..., None], Ft - gamma_t[..., None] * vt)
    xi = jnp.where(sliding[..., None], -Ft / jnp.where(kt > 0, kt, 1.0)[..., None], xi)

    mask = touching[..., None]
    return (jnp.where(mask, Fn[..., None] * normal, 0.0), jnp.where(mask, Ft, 0.0), jnp.where(mask, xi, 0.0))


@dataclass(frozen=True)
class HertzHistory:
    """LIGGGHTS 3.8 `gran model hertz tangential history` (this module's docstring): one
    per-contact state field, "history", the tangential displacement xi (m)."""

    state_sizes: dict = field(default_factory=lambda: {"history": 3})

    def __call__(self, contact: Contact, state: dict, material: Material, dt: float):
        f_normal, f_tangent, history = hertz_history(
            contact.overlap,
            contact.normal,
            contact.velocity,
            state["history"],
            contact.radius,
            contact.mass,
            material,
            dt,
        )
        return f_normal, f_tangent, {"history": history}

    def __hash__(self):
        return hash(type(self))
