"""Exact derivatives of a short rollout (jaxchute.gradients): forward mode, checkpointed reverse
mode and central finite differences agree for the angle and every contact parameter, on the
smooth S_w, the mean exit speed and the mean downstream velocity; lists that overflow raise."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import gradients as gr
from jaxchute import objective as obj
from jaxchute.config import load_config
from jaxchute.insertion import make_inflow
from jaxchute.model import build
from jaxchute.observables import exit_bins, segregation_intensity_weighted
from jaxchute.state import EXITED, FLOWING

# The small chute of tests/test_run.py (9 cm, dt 2e-5 s, float64) at 45 degrees: after 4000
# steps 26 of 150 particles have left and ~120 fly down, colliding with the pipe and each other;
# the 500-step rollout (0.01 s, ~4 Lyapunov times' worth of e-folding: tangents grow ~80x) sees
# ~60 more exits and ~20 list rebuilds.
SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
# With rolling resistance (epsd2, mu_r 0.05 on beads and walls), so that its two coefficients
# are differentiated too; the column inflow: the case's counts were measured with it.
OVERRIDES = [
    'run.precision="float64"',
    "run.dt=2e-5",
    "run.t_end=0.12",
    "run.record_every=500",
    "chute.length=0.09",
    'material.rolling_model="epsd2"',
    "material.rolling_friction=0.05",
    'insertion.mode="column"',
]
ANGLE, N_START, N_ROLLOUT, CHECKPOINT = 45.0, 4000, 500, 30  # 16 checkpointed chunks + 20 steps
# Central-difference steps: angle in degrees, the rest dimensionless. Measured on this case
# without rolling resistance, the relative error of the difference falls from ~4e-5 (h = 1e-4)
# to <= 4e-7 at these h for every parameter and scalar, and rises again below them (round-off
# amplified by the flow, and kinks of the contact law: Coulomb slip, the rolling torque's cap
# and contact onsets, which a smaller interval does not avoid). With it, the test below checks
# at each h that the difference's own noise (its change from h to h/10) is 100x below the
# derivative.
STEP = {"angle_deg": 1e-4, **dict.fromkeys(gr.Params._fields[1:], 1e-5)}
NAMES = ("S_w smooth", "mean exit speed", "mean downstream velocity")


@pytest.fixture(scope="module")
def case():
    config = load_config(SMALL, OVERRIDES)
    model = build(config)
    params = gr.params_of(config, ANGLE)
    begin = gr.start(model, make_inflow(config, seed=0), params, N_START)
    particles, state, nbrs = begin.particles, begin.state, begin.nbrs
    n_species = len(config.species)

    def scalars(final, particles):
        exits = obj.exits_of(final, particles, n_species)
        flowing = final.status == FLOWING
        return jnp.stack(
            [
                obj.segregation_intensity_weighted(exits, config.analysis.bin_width, config.analysis.smoothing, 8),
                obj.mean_exit_speed(exits),
                jnp.sum(jnp.where(flowing, final.velocity[:, 2], 0.0)) / jnp.sum(flowing),
            ]
        )

    f = gr.scalar_of_run(model, begin, N_ROLLOUT, scalars, checkpoint_every=CHECKPOINT)
    return dict(
        config=config, model=model, begin=begin, params=params, particles=particles, state=state, nbrs=nbrs, f=f
    )


@pytest.fixture(scope="module")
def derivatives(case):
    """Per parameter: (jvp, grad, central differences at h and at h/10), each (3,) over NAMES."""
    f, params, state, nbrs = case["f"], case["params"], case["state"], case["nbrs"]
    value, forward, reverse = gr.value(f), gr.forward(f), gr.reverse(f)
    v_grad, grads = reverse(params, state, nbrs)
    out = {}
    for i, name in enumerate(gr.Params._fields):
        tangent = gr.Params(*(jnp.asarray(float(j == i)) for j in range(len(params))))
        v_jvp, d_jvp = forward(params, state, nbrs, tangent)
        np.testing.assert_allclose(v_jvp, v_grad, rtol=1e-14)
        fd = []
        for h in (STEP[name], STEP[name] / 10):
            shift = gr.Params(*(p + (h if j == i else 0.0) for j, p in enumerate(params)))
            back = gr.Params(*(p - (h if j == i else 0.0) for j, p in enumerate(params)))
            fd.append((value(shift, state, nbrs) - value(back, state, nbrs)) / (2 * h))
        out[name] = tuple(np.asarray(a) for a in (d_jvp, grads[i], *fd))
    out["value"] = np.asarray(v_grad)
    return out


def test_the_start_is_a_flowing_bed_with_exits(case):
    state = case["state"]
    assert int(state.step) == N_START
    assert int(jnp.sum(state.status == EXITED)) >= 20 and int(jnp.sum(state.status == FLOWING)) >= 100
    # The stream is dilute and collisional (e = 0.9, 45 degrees): at any one step few particles
    # touch the pipe or each other, so "contacts are active" is shown by the rollout's nonzero
    # derivatives in each of the six contact parameters (test below), not by this state.


@pytest.mark.parametrize("name", gr.Params._fields)
def test_forward_reverse_and_finite_differences_agree(derivatives, name):
    d_jvp, d_grad, fd, fd_fine = derivatives[name]
    # Both modes differentiate the same program: equal to round-off (1e-10: sums in another order).
    np.testing.assert_allclose(d_grad, d_jvp, rtol=1e-10, atol=0)
    # The 1e-4; the differences themselves are converged to ~1e-6 (see STEP).
    np.testing.assert_allclose(fd, d_jvp, rtol=1e-4, atol=0, err_msg=f"d/d {name} of {NAMES}")
    # Meaningful: every derivative is far above the finite differences' own noise (their change
    # between h and h/10), so agreement to 1e-4 is not two zeros or two round-off values agreeing.
    assert np.all(np.abs(d_jvp) > 100 * np.abs(fd - fd_fine)), (name, d_jvp, fd - fd_fine)
    assert np.all(np.abs(d_jvp) > 1e-7)


def test_the_scalars_are_what_they_say(case, derivatives):
    """S_w of the rollout's end equals observables' hard S_w in the limit, and the angle moves it."""
    params, state, nbrs = case["params"], case["state"], case["nbrs"]
    capacity = int(case["begin"].capacities.contact_room(case["model"].n) * gr.ROOM)
    final, _ = jax.jit(gr.rollout(case["model"], case["particles"], N_ROLLOUT, capacity))(params, state, nbrs)
    exited = np.asarray(final.status) == EXITED
    assert exited.sum() - int(jnp.sum(state.status == EXITED)) >= 20  # exits inside the rollout
    exits = obj.exits_of(final, case["particles"], len(case["config"].species))
    t = np.asarray(final.exit_time)[exited]
    volume = np.asarray(exits.volume)[exited]
    bins = exit_bins(t, volume, np.asarray(exits.large)[exited], 0.05)
    hard = segregation_intensity_weighted(bins, float(exits.phi_bar))
    assert float(obj.segregation_intensity_weighted(exits, 0.05, 1e-9, bins.n_bins)) == pytest.approx(hard, rel=1e-10)
    assert derivatives["value"][1] == pytest.approx(
        np.linalg.norm(np.asarray(final.exit_velocity)[exited], axis=1).mean()
    )


def test_a_list_without_room_raises_and_names_the_knob(case):
    # room 0.005: no room for a touching pair in the contact list instead of the start's ~40
    assert int(case["begin"].capacities.contact_room(case["model"].n) * 0.005) == 0
    f = gr.scalar_of_run(case["model"], case["begin"], 200, lambda s, p: jnp.sum(s.velocity), room=0.005)
    with pytest.raises(gr.OutOfRoom, match="contact list .* room larger than 0.005"):
        gr.value(f)(case["params"], case["state"], case["nbrs"])
