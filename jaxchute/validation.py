"""The checks with known answers of docs/physics.md, run through the same driver as every run.

    collision(v_rel)        head-on collision of two 3 mm spheres: restitution, contact time
    incline(angle, mu)      a 3 mm sphere on the chute floor: acceleration down the slope

Both run the driver (driver.py: Verlet, contact law, walls, history, as every run) on
hand-placed particles inside the chute, far from any wall they should not touch, in float64
unless asked otherwise, recording every step.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxchute import chute, contact, driver
from jaxchute.chunk import trajectory
from jaxchute.config import Config, Species
from jaxchute.driver import SimulationFault
from jaxchute.insertion import Inflow
from jaxchute.model import build, case_inputs

RADIUS = 0.0015  # m, the reference cases' sphere

# Relative tolerances of the checks (tests/test_physics.py and `jaxchute validate` use these).
TOLERANCES = {
    # rebound/approach = e for this damping model, up to the time-step error (LIGGGHTS itself
    # is 0.1 % off at dt = 1e-5): the 1 %
    "restitution_vs_theory": 1e-2,
    # same law, same Verlet, same dt as LIGGGHTS: what is left is round-off and the 8 digits
    # LIGGGHTS printed (measured: 3e-9 for e, 1e-8 for contact times); 1e-6 keeps a 100x margin
    "collision_vs_liggghts": 1e-6,
    # Hertz's prefactor 2.87 is itself rounded (2.868...): 2 %
    "contact_time_vs_hertz": 2e-2,
    # e = 1, mu = 0 at dt = 1e-6: Verlet's energy error over a ~400-step contact is
    # O((dt/t_c)^2) ~ 1e-5; the bound
    "elastic_energy": 1e-4,
    # a = 5/7 g sin or g (sin - mu cos): the 1 % (LIGGGHTS's lever arm R - dn/2 costs 3e-4)
    "incline_vs_theory": 1e-2,
    # the same law and lever arm as LIGGGHTS, least-squares slopes of v_z over t > 0.05 s of the
    # same motion (measured: 5e-8); 1e-6 keeps a 20x margin and still sees the 3e-4 lever-arm effect
    "incline_vs_liggghts": 1e-6,
    # a sphere held by rolling resistance (epsd2, mu_r >= tan theta): epsd2 has no rolling
    # dashpot, so the sphere keeps rocking on its rolling spring and the fitted slope of v_z is
    # that oscillation's, ~1e-7 of g sin theta (measured: 8e-8 here, 5e-7 in LIGGGHTS, which
    # samples every 1 ms); both differences relative to g sin theta, 1e-5 keeps a 20x margin
    "incline_at_rest": 1e-5,
}


def _config(n_particles, dt, restitution, friction, precision, rolling_friction=0.0, rolling_model="none"):
    base = Config()
    material = dataclasses.replace(
        base.material,
        restitution=restitution,
        friction=friction,
        rolling_friction=rolling_friction,
        rolling_model=rolling_model,
    )
    wall = dataclasses.replace(base.wall, restitution=restitution, friction=friction, rolling_friction=rolling_friction)
    return dataclasses.replace(
        base,
        material=material,
        wall=wall,
        species=(Species("sphere", 2 * RADIUS, 1.0),),
        insertion=dataclasses.replace(base.insertion, n_particles=n_particles),
        run=dataclasses.replace(base.run, dt=dt, precision=precision, record_every=1),
    )


def _trajectory(model, inflow, gravity, n_steps):
    """Positions, velocities, spins and forces after every step (n_steps, N, 3): a driver run
    that records every step (chunk.trajectory)."""
    inputs = case_inputs(model, 0.0)._replace(gravity=np.asarray(gravity, model.dtype))
    (run,), _ = driver.run(model, [driver.Case(inputs, inflow)], observe=trajectory, last_step=n_steps)
    if run.fault:
        raise SimulationFault(run.fault)
    return [np.asarray(run.series[k]) for k in ("position", "velocity", "spin", "force")]


def _inflow(position, velocity):
    n = len(position)
    return Inflow(
        np.zeros(n, int), np.full(n, 2 * RADIUS), np.zeros(n), np.asarray(position, float), np.asarray(velocity, float)
    )


def collision(v_rel, dt=1e-5, restitution=0.9, friction=0.3, precision="float64"):
    """Two spheres approaching head-on at v_rel (m/s), no gravity, as LIGGGHTS's in.collision.

    Returns restitution (rebound/approach speed), contact time (s, overlap > 0, ends interpolated
    within the step), Hertz's elastic contact time, kinetic energy before and after (J), the
    largest change of total momentum (kg m/s) and the trajectory's final velocities."""
    model = build(_config(2, dt, restitution, friction, precision))
    centre = np.array([0.0, -0.01, 0.5])  # mid-chute: 13.5 mm from the floor
    gap = 0.0002  # initial surface gap (m), as the deck
    half = RADIUS + gap / 2
    position = [centre - [half, 0, 0], centre + [half, 0, 0]]
    velocity = [[v_rel / 2, 0, 0], [-v_rel / 2, 0, 0]]
    n_steps = int(round((3 * gap / v_rel + 0.002) / dt))
    x, v, _, _ = _trajectory(model, _inflow(position, velocity), np.zeros(3), n_steps)

    overlap = 2 * RADIUS - (x[:, 1, 0] - x[:, 0, 0])
    t = dt * np.arange(1, n_steps + 1)
    inside = np.flatnonzero(overlap > 0)
    a, b = inside[0], inside[-1]
    t_start = t[a - 1] + dt * (-overlap[a - 1]) / (overlap[a] - overlap[a - 1])
    t_end = t[b] + dt * overlap[b] / (overlap[b] - overlap[b + 1])

    mass = 2500.0 * 4 / 3 * np.pi * RADIUS**3
    E_star = contact.effective_youngs_modulus(5e6, 0.45, 5e6, 0.45)
    m_eff, r_eff = mass / 2, RADIUS / 2
    t_hertz = 2.87 * (m_eff**2 / (r_eff * E_star**2 * v_rel)) ** 0.2
    v_after = v[-1, 1, 0] - v[-1, 0, 0]
    momentum = mass * (v[:, 0] + v[:, 1])
    return {
        "v_rel": v_rel,
        "dt": dt,
        "restitution": v_after / v_rel,
        "contact_time": t_end - t_start,
        "hertz_contact_time": t_hertz,
        "kinetic_energy_before": 0.5 * mass * 2 * (v_rel / 2) ** 2,
        "kinetic_energy_after": 0.5 * mass * np.sum(v[-1] ** 2),
        "momentum_change": float(np.max(np.abs(momentum))),
        "max_overlap": float(overlap.max()),
    }


def incline(
    angle_deg, friction=0.3, t_end=0.2, dt=1e-5, precision="float64", rolling_friction=0.0, rolling_model="none"
):
    """A sphere released at rest, just touching the chute floor, with gravity rotated by the
    angle (as LIGGGHTS's in.incline), optionally with rolling resistance mu_r of `rolling_model`
    (as tests/data/liggghts/decks/in.incline_rolling). The floor under the sphere is the
    half-pipe's straight bottom line. Returns the measured acceleration (least-squares slope of
    v_z over the last three quarters of the run), the angular acceleration and the theories:

        rolling:  a = 5/7 g (sin theta - mu_r cos theta)      (0 if mu_r >= tan theta: it stays)
        sliding:  a = g (sin theta - mu cos theta),  spin acceleration 5 mu g cos theta / (2 R)

    It rolls where the friction can hold the contact: mu >= 2/7 tan theta + 5/7 mu_r."""
    model = build(_config(1, dt, 0.9, friction, precision, rolling_friction, rolling_model))
    position = [[0.0, -model.case.chute.radius + RADIUS, 0.3]]
    n_steps = int(round(t_end / dt))
    _, v, w, _ = _trajectory(
        model, _inflow(position, [[0.0, 0.0, 0.0]]), case_inputs(model, angle_deg).gravity, n_steps
    )
    t = dt * np.arange(1, n_steps + 1)
    late = t > t_end / 4
    accel = np.polyfit(t[late], v[late, 0, 2], 1)[0]
    spin_accel = np.polyfit(t[late], w[late, 0, 0], 1)[0]
    theta = np.deg2rad(angle_deg)
    g = chute.GRAVITY
    mu_r = rolling_friction if rolling_model != "none" else 0.0
    return {
        "angle_deg": angle_deg,
        "friction": friction,
        "rolling_friction": mu_r,
        "rolling_model": rolling_model,
        "acceleration": accel,
        "spin_acceleration": spin_accel,
        "rolling": 5 / 7 * g * max(np.sin(theta) - mu_r * np.cos(theta), 0.0),
        "sliding": g * (np.sin(theta) - friction * np.cos(theta)),
        "sliding_spin": 5 * friction * g * np.cos(theta) / (2 * RADIUS),
        "rolls": friction >= 2 / 7 * np.tan(theta) + 5 / 7 * mu_r,
        "g": g,
    }
