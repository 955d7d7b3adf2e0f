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

Rolling resistance (optional, `material.rolling_model`), as LIGGGHTS 3.8's `rolling_friction`
models (rolling_model_epsd2.h, rolling_model_cdt.h), with w the relative spin of the contact
(`Contact.spin`) and w_r = w - (w . n) n its rolling part (torsion removed):

    epsd2:  Mr += kr w_r dt,  kr = kt R*^2;  if |Mr| > mu_r R* |Fn|: Mr *= mu_r R* |Fn| / |Mr|
            (Mr, N m, is the contact's rolling state, kept in the lab frame, zero once it opens)
    cdt:    Mr = mu_r (kn dn) R* w / |w|, then its normal part removed   (no state)

The torque on body 1 is -Mr, on a particle 2 +Mr; no force.
"""

from __future__ import annotations

from dataclasses import dataclass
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
    effective ones of the contact; spin (..., 3) rad/s, the relative spin the rolling models
    see: w1 - w2 for two particles, and LIGGGHTS's (R - dn/2)/(R - dn) w1 for a wall
    (surface_model_default.h)."""

    overlap: jnp.ndarray
    normal: jnp.ndarray
    velocity: jnp.ndarray
    radius: jnp.ndarray
    mass: jnp.ndarray
    spin: jnp.ndarray


class Response(NamedTuple):
    """What a contact law gives for one or many contacts: the normal and tangential forces (N)
    on body 1, (..., 3) each (body 2 gets minus them); the law's own torque on body 1 (N m,
    (..., 3); body 2 gets minus it), or None for a law without one; the new state
    {name: (..., size)}."""

    normal: jnp.ndarray
    tangent: jnp.ndarray
    torque: jnp.ndarray | None
    state: dict


class ContactLaw(Protocol):
    """A contact law: the forces on body 1 and the new per-contact state.

    `state_sizes` names the law's per-contact state fields and their trailing sizes; a run
    keeps them per listed pair (P, size) and per particle and wall (N, W, size), zero where no
    contact is open. `law(contact, state, material, dt)` returns a `Response` for state
    {name: (..., size)}."""

    state_sizes: dict

    def __call__(self, contact: Contact, state: dict, material: Material, dt: float) -> Response: ...


class Material(NamedTuple):
    """Effective properties of one kind of contact (arrays broadcast over contacts)."""

    youngs: jnp.ndarray  # E* (Pa)
    shear: jnp.ndarray  # G* (Pa)
    beta: jnp.ndarray  # damping ratio of the restitution coefficient (<= 0)
    friction: jnp.ndarray  # Coulomb coefficient mu
    rolling_friction: jnp.ndarray  # rolling resistance coefficient mu_r (used by a rolling model)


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


class Hertz(NamedTuple):
    """The normal part of a Hertz contact: stiffnesses kn, kt (N/m), damping gamma_n, gamma_t
    (kg/s), the normal relative speed vn (m/s, < 0 approaching) and force Fn (N, along n)."""

    kn: jnp.ndarray
    kt: jnp.ndarray
    gamma_n: jnp.ndarray
    gamma_t: jnp.ndarray
    vn: jnp.ndarray
    fn: jnp.ndarray


def hertz(overlap, normal, velocity, radius, mass, material) -> Hertz:
    """The `Hertz` normal part of contacts of overlap dn (m), normal n, relative velocity v (m/s),
    effective radius R* (m) and mass m* (kg) (this module's docstring)."""
    root = _safe_sqrt(radius * overlap)
    Sn = 2.0 * material.youngs * root
    St = 8.0 * material.shear * root
    gamma_n = -2.0 * SQRT_FIVE_SIXTHS * material.beta * _safe_sqrt(Sn * mass)
    gamma_t = -2.0 * SQRT_FIVE_SIXTHS * material.beta * _safe_sqrt(St * mass)
    kn = 2.0 / 3.0 * Sn
    vn = dot(velocity, normal)
    return Hertz(kn, St, gamma_n, gamma_t, vn, kn * overlap - gamma_n * vn)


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
    h = hertz(overlap, normal, velocity, radius, mass, material)
    kt, Fn = h.kt, h.fn
    vt = velocity - h.vn[..., None] * normal

    xi = history + vt * dt
    xi = xi - _dot(xi, normal) * normal
    Ft = -kt[..., None] * xi
    Ft_elastic = kt * _safe_sqrt(dot(xi, xi))  # xi = 0 in padding slots: no NaN in grad
    Ft_coulomb = material.friction * jnp.abs(Fn)
    sliding = Ft_elastic > Ft_coulomb
    ratio = Ft_coulomb / jnp.where(sliding, Ft_elastic, 1.0)
    Ft = jnp.where(sliding[..., None], Ft * ratio[..., None], Ft - h.gamma_t[..., None] * vt)
    xi = jnp.where(sliding[..., None], -Ft / jnp.where(kt > 0, kt, 1.0)[..., None], xi)

    mask = touching[..., None]
    return (jnp.where(mask, Fn[..., None] * normal, 0.0), jnp.where(mask, Ft, 0.0), jnp.where(mask, xi, 0.0))


def _rolling_part(spin, normal):
    """w - (w . n) n: the relative spin without its torsion about the normal."""
    return spin - _dot(spin, normal) * normal


@dataclass(frozen=True)
class Epsd2:
    """LIGGGHTS 3.8 `rolling_friction epsd2` (torsionTorque off): an elastic rolling spring of
    stiffness kt R*^2 whose torque is capped at mu_r R* |Fn|; state "rolling_torque" (N m)."""

    state_sizes = {"rolling_torque": 3}

    def __call__(self, contact: Contact, state: dict, h: Hertz, material: Material, dt: float):
        """(torque on body 1 (..., 3) N m, new state) of touching contacts; zero elsewhere."""
        r = contact.radius
        spring = state["rolling_torque"] + (h.kt * r * r * dt)[..., None] * _rolling_part(contact.spin, contact.normal)
        magnitude = _safe_sqrt(dot(spring, spring))
        limit = material.rolling_friction * r * jnp.abs(h.fn)
        capped = magnitude > limit
        spring = jnp.where(capped[..., None], spring * (limit / jnp.where(capped, magnitude, 1.0))[..., None], spring)
        spring = jnp.where((contact.overlap > 0)[..., None], spring, 0.0)
        return -spring, {"rolling_torque": spring}


@dataclass(frozen=True)
class Cdt:
    """LIGGGHTS 3.8 `rolling_friction cdt` (torsionTorque off): a constant torque
    mu_r (kn dn) R* against the relative spin, without its normal part; no state."""

    state_sizes = {}

    def __call__(self, contact: Contact, state: dict, h: Hertz, material: Material, dt: float):
        """(torque on body 1 (..., 3) N m, {}) of touching contacts; zero elsewhere."""
        w = contact.spin
        speed = _safe_sqrt(dot(w, w))
        size = material.rolling_friction * h.kn * contact.overlap * contact.radius
        torque = (size / jnp.where(speed > 0, speed, 1.0))[..., None] * w
        torque = _rolling_part(torque, contact.normal)
        live = (contact.overlap > 0) & (speed > 0)
        return jnp.where(live[..., None], -torque, 0.0), {}


ROLLING_MODELS = {"epsd2": Epsd2, "cdt": Cdt}
"""The rolling resistance models by their `material.rolling_model` (and LIGGGHTS) names."""


@dataclass(frozen=True)
class HertzHistory:
    """LIGGGHTS 3.8 `gran model hertz tangential history` (this module's docstring), with an
    optional rolling resistance model (`Epsd2`, `Cdt`, or None). Its per-contact state:
    "history", the tangential displacement xi (m), and the rolling model's."""

    rolling: Epsd2 | Cdt | None = None

    @property
    def state_sizes(self) -> dict:
        return {"history": 3, **(self.rolling.state_sizes if self.rolling else {})}

    def __call__(self, contact: Contact, state: dict, material: Material, dt: float) -> Response:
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
        if self.rolling is None:
            return Response(f_normal, f_tangent, None, {"history": history})
        h = hertz(contact.overlap, contact.normal, contact.velocity, contact.radius, contact.mass, material)
        torque, rolling_state = self.rolling(contact, state, h, material, dt)
        return Response(f_normal, f_tangent, torque, {"history": history, **rolling_state})
