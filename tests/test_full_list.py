"""The prototype of the full list in rows (experiments/tools/full_list.py), in float64: each pair's two slots exactly
opposite, momentum kept, the half list's trajectory, and the rows' state carried at a rebuild."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from experiments.tools import full_list
from jaxchute import neighbors, periodic_bed
from jaxchute.config import load_config
from jaxchute.model import build, case_inputs, contact_fields, initial_state
from jaxchute.room import Capacities
from jaxchute.state import FLOWING
from jaxchute.step import advance, interact, step_parts, step_with_rebuild

CONFIG = "configs/periodic.toml"


def _squeezed_bed():
    """(model, inputs, particles, state, nbrs) of a 600-bead periodic bed in float64 pressed
    together (its filling's four layers at 0.8 of their spacing, the lowest on the base: the
    large beads overlap), flowing with random velocities and spins."""
    cfg = load_config(CONFIG, ["periodic.n_particles=600", "run.precision=float64"])
    model = build(cfg)
    inputs = case_inputs(model, cfg.chute.angle_deg)

    inflow = periodic_bed.inflow(cfg, 0)
    particles, state, _ = initial_state(model, inflow, Capacities.initial(model))
    rng = np.random.default_rng(3)
    n, base = model.n, model.domain.n_frozen
    position = np.asarray(state.position).copy()
    lowest = np.min(position[base:, 1])
    position[base:, 1] = 0.0024 + 0.8 * (position[base:, 1] - lowest)
    velocity = np.zeros((n, 3))
    velocity[base:] = rng.normal(0.0, 0.2, (n - base, 3))
    spin = np.zeros((n, 3))
    spin[base:] = rng.normal(0.0, 50.0, (n - base, 3))
    status = np.where(np.arange(n) < base, np.asarray(state.status), FLOWING)
    state = state.set(
        position=jnp.asarray(position),
        velocity=jnp.asarray(velocity),
        spin=jnp.asarray(spin),
        status=jnp.asarray(status),
    )
    nbrs = neighbors.allocate(model.neighbor_fn, model.domain.grid, state.position, 40 * n, 200, particles.radius)
    assert not neighbors.overflowed(nbrs)
    return model, inputs, particles, state.set(pair=contact_fields(model.law, nbrs.idx.shape[1], model.dtype)), nbrs


def _mirror(rows, n):
    """(partner, partner's slot of the row's particle) of every slot, and whether it is listed."""
    j = jnp.minimum(rows, n - 1)
    at = jnp.sum(rows[j] < jnp.arange(n)[:, None, None], axis=-1)  # rows ascending: i's place in row j
    return j, jnp.minimum(at, rows.shape[1] - 1), rows < n


def test_rows_hold_each_listed_pair_both_ways():
    n = 5
    idx = jnp.asarray([[0, 0, 1, 3, 5], [1, 4, 3, 4, 5]])  # the last: padding
    rows, most = full_list.rows_from_pairs(idx, n, 3)
    assert int(most) == 2
    assert np.asarray(rows).tolist() == [[1, 4, 5], [0, 3, 5], [5, 5, 5], [1, 4, 5], [0, 3, 5]]


def test_remap_rows_carries_each_partners_state():
    n = 4
    old = jnp.asarray([[1, 3, 4], [0, 4, 4], [4, 4, 4], [0, 4, 4]])
    new = jnp.asarray([[2, 3, 4], [4, 4, 4], [0, 3, 4], [0, 2, 4]])
    history = jnp.arange(1.0, 13.0).reshape(4, 3, 1) * jnp.asarray([1.0, -1.0])  # (N, K, 2)
    out = np.asarray(full_list.remap_rows({"history": history}, old, new, n)["history"])
    expected = np.zeros((4, 3, 2))
    expected[0, 1] = np.asarray(history[0, 1])  # 0 - 3 kept, 0 - 2 new
    expected[3, 0] = np.asarray(history[3, 0])  # 3 - 0 kept
    np.testing.assert_array_equal(out, expected)


def test_rows_are_antisymmetric_bit_for_bit_and_follow_the_half_list():
    """Over 300 steps of a squeezed, spinning bed: each pair's two slots' forces and histories
    exactly opposite every step (the same formulas with swapped arguments, all exact under
    negation); the pair forces sum to zero to rounding; the trajectory that of the half list
    to 1e-12 of a diameter and 1e-10 of the speeds (only the sums' order differs, ~1e-16 at the
    first step, grown by the flow's chaos)."""
    model, inputs, particles, state, nbrs = _squeezed_bed()
    n = model.n
    _, most = full_list.rows_from_pairs(nbrs.idx, n, 1)
    k = int(most) + 4
    rows, _ = full_list.rows_from_pairs(nbrs.idx, n, k)
    row_state = state.set(pair={"history": jnp.zeros((n, k, 3))})
    j, k_other, listed = _mirror(rows, n)
    parts = step_parts(model, particles, inputs, 4 * n)

    def rows_step(s, _):
        s = advance(s, particles, model)
        force, _, new, live = full_list.slot_contacts(s, particles, rows, model, inputs.pair_material)
        s = interact(s, particles, rows, inputs, inputs.gravity, model, 4 * n, pairs=full_list.row_forces)
        mirror = jnp.where(listed[..., None], s.pair["history"] + s.pair["history"][j, k_other], 0.0)
        opposite = jnp.where(listed[..., None], force + force[j, k_other], 0.0)
        total = jnp.sum(force, axis=(0, 1)) / jnp.maximum(jnp.sum(jnp.abs(force)), 1e-300)
        return s, (s.position, s.velocity, jnp.max(jnp.abs(mirror)), jnp.max(jnp.abs(opposite)), total, jnp.sum(live))

    def half_step(carry, _):
        s, nb, _ = step_with_rebuild(*carry, parts._replace(needs_rebuild=lambda s, nb: jnp.asarray(False)))
        return (s, nb), (s.position, s.velocity)

    steps = 300
    _, (x_rows, v_rows, mirror, opposite, total, touching) = jax.jit(lambda s: lax.scan(rows_step, s, None, steps))(
        row_state
    )
    _, (x_half, v_half) = jax.jit(lambda c: lax.scan(half_step, c, None, steps))((state, nbrs))
    assert int(jnp.min(touching)) > 40  # slots in contact in every step (186 at the start)
    assert float(jnp.max(mirror)) == 0.0 and float(jnp.max(opposite)) == 0.0
    assert float(jnp.max(jnp.abs(total))) < 1e-14
    diameter = 2 * float(jnp.min(particles.radius))
    speed = float(jnp.sqrt(jnp.mean(jnp.sum(v_half[-1] ** 2, -1))))
    gap = neighbors.minimum_image(x_rows - x_half, model.domain.grid)
    assert float(jnp.max(jnp.abs(gap))) < 1e-12 * diameter
    assert float(jnp.max(jnp.abs(v_rows - v_half))) < 1e-10 * speed
