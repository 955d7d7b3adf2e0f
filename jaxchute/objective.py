"""Smooth scalars of a run's exits, to differentiate: soft-binned S (Eq. 5) and S_w, mean exit
speed, throughput, time to empty the chute. Pure jax; each tends to its hard value as `smoothing` -> 0.

Soft bins. Each exit time t_p is read as blurred by a Gaussian of standard deviation
sigma = `smoothing` (s): particle p belongs to bin i = [e_i, e_i+1) with the probability

    m_pi = Phi((e_i+1 - t_p) / sigma) - Phi((e_i - t_p) / sigma)        (Phi: normal CDF)

so the bin's count, volume V_i and large volume L_i are expected values, phi_i = L_i / V_i, and
the weight of bin i in Eq. 5's mean over non-empty bins is the probability that it is not empty,
w_i = 1 - prod_p (1 - m_pi). As sigma -> 0, m_pi -> the hard 0/1 membership and w_i -> the
indicator of a non-empty bin: S and S_w become jaxchute.observables's.

The grid. observables.py starts the bins at the first exit, t0 = min_p t_p. A min is continuous
but switches particle where two exits swap order, so here t0 is the soft minimum
t0 = -sigma log sum_p exp(-t_p / sigma) (smooth, within sigma log(n) below the min, -> the min as
sigma -> 0), or a time given by the caller and held fixed (then the grid does not move with the
parameters at all). The bins are e_i = t0 + i bin_width, i = 0 .. n_bins, with the first bin
open below (an exit before t0 counts in bin 0, where the hard convention's first exit is) and
the last open above (an exit exactly on an inner edge is shared half and half where the hard
convention gives it to the bin above: a set of measure zero); `n_bins` is static (a shape) and
must exceed (t_last - t0) / bin_width for the last bin to be a real one (`bins_needed`). Extra
bins are empty and weigh nothing.

The set of exited particles is held fixed by the caller's `exited` mask: a particle that crosses
the exit just before or just after the end of a rollout changes it discontinuously; over a
complete run (every particle out) the set is fixed apart from lost particles.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr

from jaxchute.observables import OBJECTIVES, declared
from jaxchute.state import EXITED, WAITING, Particles, State


class Exits(NamedTuple):
    """Per particle (N,): exit time (s; any value where not exited), exit velocity (N, 3) (m/s),
    whether it exited, its volume (m^3), whether it is of the large species; and phi_bar, the
    large volume fraction of the inserted particles."""

    time: jnp.ndarray
    velocity: jnp.ndarray
    exited: jnp.ndarray
    volume: jnp.ndarray
    large: jnp.ndarray
    phi_bar: jnp.ndarray


def exits_of(
    state: State, particles: Particles, n_species: int, large_species: int | None = None, large_diameter: float = 0.0
) -> Exits:
    """The exits of a run's state; "large" are the particles of `large_species` (index, default
    the last of `n_species`; pass config.large_species_index(cfg)), or where `large_diameter` > 0
    (m, analysis.large_diameter) those at least that big (compared in the run's precision);
    phi_bar as engine.collect has it."""
    exited = state.status == EXITED
    volume = 4.0 / 3.0 * jnp.pi * particles.radius**3
    if large_diameter > 0:
        large = 2 * particles.radius >= jnp.asarray(large_diameter, particles.radius.dtype)
    else:
        large = particles.species == (n_species - 1 if large_species is None else large_species)
    inserted = jnp.where(state.status != WAITING, volume, 0.0)
    phi_bar = jnp.sum(jnp.where(large, inserted, 0.0)) / jnp.maximum(jnp.sum(inserted), jnp.finfo(volume.dtype).tiny)
    return Exits(
        jnp.where(exited, state.exit_time, 0.0),
        jnp.where(exited[:, None], state.exit_velocity, 0.0),
        exited,
        volume,
        large,
        phi_bar,
    )


def bins_needed(exit_time, bin_width):
    """n_bins for host-side exit times (s): floor((t_last - t_first) / bin_width) + 1, as observables."""
    t = np.asarray(exit_time, np.float64)
    return int(math.floor((t.max() - t.min()) / bin_width)) + 1


def _masked_time(exits: Exits):
    return jnp.where(exits.exited, exits.time, 0.0)


def soft_min_time(exits: Exits, smoothing):
    """-sigma log sum_p exp(-t_p / sigma) over the exited particles (s): the first exit, smoothly."""
    return -smoothing * jax.nn.logsumexp(-_masked_time(exits) / smoothing, b=exits.exited.astype(exits.time.dtype))


def soft_max_time(exits: Exits, smoothing):
    """sigma log sum_p exp(t_p / sigma) over the exited particles (s): the time the last one left,
    i.e. the time to empty the chute (counted from t = 0), smoothly; above the max by <= sigma log(n)."""
    return smoothing * jax.nn.logsumexp(_masked_time(exits) / smoothing, b=exits.exited.astype(exits.time.dtype))


def soft_bins(exits: Exits, bin_width, smoothing, n_bins: int, t0=None):
    """Expected (count, volume V_i, large volume L_i, probability not empty w_i), each (n_bins,),
    of the soft bins (module docstring); t0 (s) defaults to the soft first exit."""
    t = _masked_time(exits)
    start = soft_min_time(exits, smoothing) if t0 is None else t0
    inner = start + bin_width * jnp.arange(1, n_bins, dtype=t.dtype)  # (B-1,)
    below = ndtr((inner[None, :] - t[:, None]) / smoothing)  # P(t_p < e_i)
    n = t.shape[0]
    cdf = jnp.concatenate([jnp.zeros((n, 1), t.dtype), below, jnp.ones((n, 1), t.dtype)], axis=1)
    member = jnp.diff(cdf, axis=1) * exits.exited[:, None]  # m_pi, (N, B)
    member = jnp.clip(member, 0.0, 1.0)
    count = jnp.sum(member, axis=0)
    volume = exits.volume @ member
    large = jnp.where(exits.large, exits.volume, 0.0) @ member
    # log prod (1 - m): m = 1 exactly (an exit deep inside its bin) must give w = 1 with a finite derivative
    log_empty = jnp.sum(jnp.log1p(-jnp.minimum(member, 1.0 - jnp.finfo(t.dtype).epsneg)), axis=0)
    return count, volume, large, -jnp.expm1(log_empty)


def _phi_terms(volume, large, phi_bar):
    """(phi_i - phi_bar)^2 and V_i (phi_i - phi_bar)^2 = (L_i - phi_bar V_i)^2 / V_i; 0 where V_i = 0."""
    some = volume > jnp.finfo(volume.dtype).tiny * 1e10
    safe = jnp.where(some, volume, 1.0)
    phi = jnp.where(some, large / safe, phi_bar)
    return (phi - phi_bar) ** 2, jnp.where(some, (large - phi_bar * volume) ** 2 / safe, 0.0)


def _safe_root(x):
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def segregation_intensity(exits: Exits, bin_width, smoothing, n_bins: int, t0=None):
    """Smooth Eq. 5: S = sqrt(sum_i w_i (phi_i - phi_bar)^2 / sum_i w_i), w_i = P(bin i not empty)."""
    _, volume, large, weight = soft_bins(exits, bin_width, smoothing, n_bins, t0)
    square, _ = _phi_terms(volume, large, exits.phi_bar)
    return _safe_root(jnp.sum(weight * square) / jnp.maximum(jnp.sum(weight), jnp.finfo(volume.dtype).tiny))


def segregation_intensity_weighted(exits: Exits, bin_width, smoothing, n_bins: int, t0=None):
    """Smooth S_w = sqrt(sum_i V_i (phi_i - phi_bar)^2 / sum_i V_i): the default objective."""
    _, volume, large, _ = soft_bins(exits, bin_width, smoothing, n_bins, t0)
    _, weighted = _phi_terms(volume, large, exits.phi_bar)
    return _safe_root(jnp.sum(weighted) / jnp.maximum(jnp.sum(volume), jnp.finfo(volume.dtype).tiny))


def mean_exit_speed(exits: Exits):
    """Mean speed |v| (m/s) of the exited particles when they crossed z = L (no smoothing needed)."""
    speed = _safe_root(jnp.sum(exits.velocity**2, axis=-1))
    n = jnp.sum(exits.exited)
    return jnp.sum(jnp.where(exits.exited, speed, 0.0)) / jnp.maximum(n, 1)


THROUGHPUT_SPAN = math.sqrt(12.0)
"""The span T of exits at a constant rate over T, in units of their times' standard deviation."""


def throughput(exits: Exits, density):
    """The mass rate (kg/s) leaving through the exit: Q = M / T, M the exited particles' mass
    (kg; `density` kg/m^3 times their volumes), T the time the exits span, measured as
    THROUGHPUT_SPAN times the mass-weighted standard deviation of their exit times (s): exactly
    the span of a stream leaving at a constant rate, and smooth in every exit time, where the
    first-to-last interval moves with two particles only. NaN with no spread (fewer than two
    exits)."""
    mass = jnp.where(exits.exited, density * exits.volume, 0.0)
    total = jnp.sum(mass)
    share = mass / jnp.maximum(total, jnp.finfo(mass.dtype).tiny)
    mean = jnp.sum(share * exits.time)
    spread = _safe_root(jnp.sum(share * (exits.time - mean) ** 2))
    some = (jnp.sum(exits.exited) >= 2) & (spread > 0)
    return jnp.where(some, total / jnp.where(some, THROUGHPUT_SPAN * spread, 1.0), jnp.nan)


def time_to_empty(exits: Exits, smoothing):
    """The time (s) the last exited particle left, as a soft max of width `smoothing` (s)."""
    return soft_max_time(exits, smoothing)


def objective(name, bin_width, smoothing, n_bins: int, t0=None):
    """f(exits) -> scalar: the smooth twin of the observable `name` (one of OBJECTIVES; the
    project's default is S_w), with the config's analysis.bin_width and analysis.smoothing (s),
    `n_bins` soft bins (static) from `t0` (s; default the soft first exit)."""
    if name not in OBJECTIVES:
        raise ValueError(f"objective {name!r}: one of {', '.join(OBJECTIVES)}")
    o = declared(name)
    given = {"bin_width": bin_width, "smoothing": smoothing, "n_bins": n_bins, "t0": t0}
    fn = globals()[o.smooth]
    args = [given[a] for a in o.smooth_args]
    return lambda exits: fn(exits, *args)
