"""A prototype (issue 28): the pair contacts in rows, a full neighbour list in a dense (N, K)
layout, for step.interact(pairs=...). Measured against the half list by bench_layout.py (it lost).

Row i holds particle i's listed partners, ascending, padded with n (no particle); each pair
{i, j} is listed twice, once in each row. Each particle evaluates the contact law from its own
end on every slot of its row and sums its row: no compaction of the touching pairs and no
scatter-add. The contact state lives in the row slots, {name: (N, K, ...)}: slot (i, k) holds the
state of i against nbr[i, k] (the tangential history of i relative to j).

The two ends of a pair compute the same formulas with their arguments swapped; every quantity the
law sees changes sign exactly under the swap (gap and normal, relative velocity and spin, history)
or stays exactly the same (overlap, R*, m*, |Fn|, the sliding test). Compiled, that is not
enough (a fused multiply-add makes a * b + c * d and c * d + a * b differ in the last bit), so
both ends evaluate the law on the same operands, the lower id as body 1, and take its results
with their sign: F_ji = -F_ij and xi_ji = -xi_ij bit for bit, step after step
(tests/test_full_list.py), and each pair's torques are those of the half list. The sums over a
row run in one fixed order, so the result does not depend on the hardware's scatter order.

At a rebuild each slot's state moves with its partner id: the new row looks each partner up in
the old row (both ascending), a new partner starts from zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxchute import neighbors
from jaxchute.contact import Contact, Material, dot
from jaxchute.state import FLOWING, FROZEN, WAITING


def rows_from_pairs(idx, n: int, k: int):
    """(partners (N, K) int32, ascending, padded with n; the most partners a particle has) of
    the half list idx (2, P) of n particles (padding n), each pair written into both rows.
    Partners past the first `k` of a row are left out (an overflow: most > k)."""
    i, j = idx
    valid = jnp.concatenate([i < n, i < n])
    first = jnp.where(valid, jnp.concatenate([i, j]), n)
    second = jnp.where(valid, jnp.concatenate([j, i]), n)
    key_type = jnp.int32 if (n + 1) ** 2 < 2**31 else jnp.int64
    key = jnp.sort(first.astype(key_type) * (n + 1) + second)  # by row, then partner
    first, second = (key // (n + 1)).astype(jnp.int32), (key % (n + 1)).astype(jnp.int32)
    count = jax.ops.segment_sum(jnp.ones_like(first), first, num_segments=n + 1, indices_are_sorted=True)
    start = jnp.cumsum(count) - count
    slot = jnp.arange(first.shape[0], dtype=jnp.int32) - start[first]
    rows = jnp.full((n, k), n, jnp.int32).at[first, slot].set(second, mode="drop")  # row n: padding, dropped
    return rows, jnp.max(count[:n])


def remap_rows(state: dict, old_rows, new_rows, n: int) -> dict:
    """The row state {name: (N, K, ...)} aligned with old_rows moved to new_rows (both (N, K),
    ascending, padded with n): each slot takes the state of its partner's old slot, a new
    partner zero."""
    k = old_rows.shape[1]
    at = jnp.minimum(jax.vmap(jnp.searchsorted)(old_rows, new_rows), k - 1)
    found = (jnp.take_along_axis(old_rows, at, axis=1) == new_rows) & (new_rows < n)

    def carry(x):
        moved = jnp.take_along_axis(x, at.reshape(at.shape + (1,) * (x.ndim - 2)), axis=1)
        return jnp.where(found.reshape(found.shape + (1,) * (x.ndim - 2)), moved, 0)

    return {name: carry(x) for name, x in state.items()}


def _table(state, particles):
    """(N + 1, 12) per particle: position, velocity, spin, radius, mass, kind (1 waiting or
    frozen, 2 flowing, 0 gone: a pair interacts where the product is at least 2); the last row
    the padding partner n (all zero)."""
    obstacle = (state.status == WAITING) | (state.status == FROZEN)
    kind = jnp.where(obstacle, 1.0, jnp.where(state.status == FLOWING, 2.0, 0.0))
    table = jnp.concatenate(
        [state.position, state.velocity, state.spin, particles.radius[:, None], particles.mass[:, None], kind[:, None]],
        axis=1,
    )
    return jnp.concatenate([table, jnp.zeros((1, table.shape[1]), table.dtype)])


def _ends(own, other, me, partner):
    """(the pair's lower id end's `_table` rows, the higher's, +1 where the row's particle `me`
    is the lower (...,) else -1) of slots of `me` against `partner` (padding n: the row's own
    particle is the lower)."""
    first = (me < partner)[..., None]
    return jnp.where(first, own, other), jnp.where(first, other, own), jnp.where(first[..., 0], 1.0, -1.0)


def _touching(lo, hi, grid):
    """(gap from hi to lo (..., 3) m, its square (...,), whether they touch (...,)) of a pair's
    `_ends`."""
    gap = neighbors.minimum_image(lo[..., 0:3] - hi[..., 0:3], grid)
    dist2 = dot(gap, gap)
    reach = lo[..., 9] + hi[..., 9]
    return gap, dist2, (lo[..., 11] * hi[..., 11] >= 2.0) & (dist2 < reach**2)


def _law(own, other, partner, history: dict, particles, model, material: Material):
    """(force (..., 3) N, torque (..., 3) N m, new state, touching (...,)) on i of its contacts
    with `partner` (...,), own and other their `_table` rows, `history` their state (of i
    relative to the partner).

    Both ends of a pair evaluate the law on the same operands, the lower id's end as body 1
    (its state: the row's, negated at the higher end), and take its results with their sign:
    the same bits at both ends whatever the compiler fuses (a + b and a * b commute, but a
    fused multiply-add makes a * b + c * d and c * d + a * b differ in the last bit)."""
    n = particles.species.shape[0]
    me = jnp.arange(n).reshape((-1,) + (1,) * (partner.ndim - 1))
    lo, hi, sign = _ends(own, other, me, partner)
    v_1, w_1, r_1, m_1 = lo[..., 3:6], lo[..., 6:9], lo[..., 9], lo[..., 10]
    v_2, w_2, r_2, m_2 = hi[..., 3:6], hi[..., 6:9], hi[..., 9], hi[..., 10]
    gap, dist2, live = _touching(lo, hi, model.domain.grid)
    dist = jnp.sqrt(jnp.where(live, dist2, 1.0))
    normal = gap / dist[..., None]
    reach = r_1 + r_2
    overlap = jnp.where(live, reach - dist, 0.0)
    lever_1 = r_1 - 0.5 * overlap
    lever_2 = r_2 - 0.5 * overlap
    rolling = lever_1[..., None] * w_1 + lever_2[..., None] * w_2
    velocity = v_1 - v_2 - jnp.cross(rolling, normal)
    radius = r_1 * r_2 / reach  # 0 against the padding (r_2 = 0, m_2 = 0)
    mass = m_1 * m_2 / (m_1 + m_2)
    species = jnp.concatenate([particles.species, particles.species[:1]])
    species_me, species_partner = species[me], species[partner]
    first = sign > 0
    pick = Material(
        *(
            field[jnp.where(first, species_me, species_partner), jnp.where(first, species_partner, species_me)]
            for field in material
        )
    )
    signed = sign[..., None]
    state = {f: signed * v for f, v in history.items()}
    response = model.law(Contact(overlap, normal, velocity, radius, mass, w_1 - w_2), state, pick, model.dt)
    # on 1: -lever_1 n x Ft + M; on 2: -lever_2 n x Ft - M (the forces opposite)
    n_cross_t = jnp.cross(normal, response.tangent)
    lever = jnp.where(first, lever_1, lever_2)[..., None]
    torque = -lever * n_cross_t
    if response.torque is not None:
        torque = torque + signed * response.torque
    force = signed * (response.normal + response.tangent)
    return force, torque, {f: signed * v for f, v in response.state.items()}, live


def slot_contacts(state, particles, rows, model, material: Material):
    """Per slot of `rows` (N, K): the force (N, K, 3) N and torque (N, K, 3) N m on the row's
    particle from its contact with the slot's partner, the new contact state {name: (N, K, ...)}
    and whether they touch (N, K). `material`: (S, S) by species pair. The same rules as
    step.pair_forces (waiting and frozen particles are obstacles; two of them never interact),
    evaluated from the row's own end."""
    table = _table(state, particles)
    return _law(table[:-1, None, :], table[rows], rows, state.pair, particles, model, material)


def touching_slots(state, particles, rows, model):
    """(N, K) whether each slot of `rows` touches its partner."""
    n = rows.shape[0]
    table = _table(state, particles)
    lo, hi, _ = _ends(table[:-1, None, :], table[rows], jnp.arange(n)[:, None], rows)
    return _touching(lo, hi, model.domain.grid)[2]


def row_forces(state, particles, rows, model, material: Material, width: int | None = None):
    """Force (N, 3) N, torque (N, 3) N m and the new row state {name: (N, K, ...)} of the
    particle-particle contacts of `rows` (N, K), each row summed in slot order; and how many
    pairs touch.

    Without `width` the law runs on every slot (`slot_contacts`). With it, a first gather tests
    which slots touch and the law runs on each row's first `width` touching slots only (their
    state gathered out of the row and back: no scatter); a row's contacts past `width` are left
    out (an overflow: `touching_slots` counts them)."""
    if width is None:
        force, torque, new, live = slot_contacts(state, particles, rows, model, material)
        return jnp.sum(force, axis=1), jnp.sum(torque, axis=1), new, jnp.sum(live.astype(jnp.int32)) // 2
    n, k = rows.shape
    table = _table(state, particles)
    own = table[:-1, None, :]
    live = touching_slots(state, particles, rows, model)
    within = neighbors.running_count(live, axis=1)  # (N, K) inclusive count of touching slots
    at = jnp.sum(within[:, None, :] < jnp.arange(1, width + 1, dtype=jnp.int32)[None, :, None], axis=-1)  # (N, C)
    partner = jnp.take_along_axis(jnp.concatenate([rows, jnp.full((n, 1), n, rows.dtype)], axis=1), at, axis=1)

    def to_contacts(x):  # (N, K, ...) -> (N, C, ...), zero past a row's contacts
        padded = jnp.concatenate([x, jnp.zeros_like(x[:, :1])], axis=1)
        return jnp.take_along_axis(padded, at.reshape(at.shape + (1,) * (x.ndim - 2)), axis=1)

    force, torque, new, _ = _law(
        own, table[partner], partner, {f: to_contacts(v) for f, v in state.pair.items()}, particles, model, material
    )
    place = jnp.clip(within - 1, 0, width - 1)
    kept = live & (within <= width)

    def to_slots(x):  # (N, C, ...) -> (N, K, ...)
        moved = jnp.take_along_axis(x, place.reshape(place.shape + (1,) * (x.ndim - 2)), axis=1)
        return jnp.where(kept.reshape(kept.shape + (1,) * (x.ndim - 2)), moved, 0)

    return (
        jnp.sum(force, axis=1),
        jnp.sum(torque, axis=1),
        {f: to_slots(v) for f, v in new.items()},
        within[:, -1].sum() // 2,
    )
