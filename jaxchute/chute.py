"""The chute: a half-pipe of radius Rc about the z axis from z = 0 to z = L, closed at z = 0,
inclined by an angle that enters only through gravity (the walls never move).

Frame (docs/physics.md): x cross-stream, y normal to the floor (up = +y), z downstream.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxchute.walls import EndWall, HalfPipe

GRAVITY = 9.81  # m/s^2, as in the reference decks


def gravity(angle_deg):
    """Gravity (m/s^2) in the chute frame for a chute inclined by angle_deg to the horizontal."""
    theta = jnp.deg2rad(angle_deg)
    return GRAVITY * jnp.stack([jnp.zeros_like(theta), -jnp.cos(theta), jnp.sin(theta)])


def walls(radius: float, length: float) -> tuple:
    """The chute's walls (walls.py): the half-pipe, then the closed top end."""
    return (HalfPipe(radius, length), EndWall(radius))


def over_the_rim(position, pipe_radius):
    """True for particles knocked over the open rim (y > 0 and |x| > Rc): lost to the chute."""
    return (position[..., 1] > 0) & (jnp.abs(position[..., 0]) > pipe_radius)
