"""Rolling resistance (contact.Epsd2, contact.Cdt): the law's torque against LIGGGHTS 3.8's
formulas on hand-made contacts, its config checks, and conservation in a run. The incline
checks against theory and LIGGGHTS's runs are in tests/test_physics.py."""

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxchute import contact, validation
from jaxchute.config import ConfigError, config_from_dict
from jaxchute.model import law_of

MATERIAL = contact.Material(
    youngs=jnp.float64(contact.effective_youngs_modulus(5e6, 0.45, 5e6, 0.45)),
    shear=jnp.float64(contact.effective_shear_modulus(5e6, 0.45, 5e6, 0.45)),
    beta=contact.damping_beta(jnp.float64(0.9)),
    friction=jnp.float64(0.3),
    rolling_friction=jnp.float64(0.1),
)
DT = 1e-5


def _contact(overlap, spin, normal=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, -0.01)):
    """One contact of two 1.5 mm beads (R* = 0.75 mm, m* = half a bead)."""
    mass = 2500.0 * 4 / 3 * np.pi * 0.0015**3 / 2
    return contact.Contact(
        jnp.float64(overlap),
        jnp.asarray(normal),
        jnp.asarray(velocity),
        jnp.float64(0.00075),
        jnp.float64(mass),
        jnp.asarray(spin, jnp.float64),
    )


def _state(law, rolling_torque=(0.0, 0.0, 0.0)):
    state = {name: jnp.zeros(size) for name, size in law.state_sizes.items()}
    if "rolling_torque" in state:
        state["rolling_torque"] = jnp.asarray(rolling_torque, jnp.float64)
    return state


def test_default_law_has_no_rolling_state_or_torque():
    law = contact.HertzHistory()
    assert law.state_sizes == {"history": 3}
    assert law(_contact(1e-5, (0.0, 50.0, 0.0)), _state(law), MATERIAL, DT).torque is None


def test_epsd2_spring_then_cap():
    """A small rotation charges the spring kr w_r dt (kr = kt R*^2); a large one is capped at
    mu_r R* |Fn| (LIGGGHTS's rolling_model_epsd2.h); the torque on body 1 opposes its spin."""
    law = contact.HertzHistory(contact.Epsd2())
    c = _contact(1e-5, (0.0, 2.0, 0.0))
    h = contact.hertz(c.overlap, c.normal, c.velocity, c.radius, c.mass, MATERIAL)
    r = law(c, _state(law), MATERIAL, DT)
    spring = float(h.kt * c.radius**2 * 2.0 * DT)
    assert spring < 0.1 * float(MATERIAL.rolling_friction * c.radius * abs(h.fn))  # below the cap
    np.testing.assert_allclose(r.state["rolling_torque"], [0.0, spring, 0.0], rtol=1e-14)
    np.testing.assert_allclose(r.torque, [0.0, -spring, 0.0], rtol=1e-14)

    big = law(c, _state(law, (0.0, 1.0, 0.0)), MATERIAL, DT)  # 1 N m: far above the cap
    cap = float(MATERIAL.rolling_friction * c.radius * abs(h.fn))
    np.testing.assert_allclose(np.linalg.norm(big.state["rolling_torque"]), cap, rtol=1e-14)
    np.testing.assert_allclose(big.torque, [0.0, -cap, 0.0], rtol=1e-14)


def test_epsd2_ignores_torsion_and_opens_to_zero():
    law = contact.HertzHistory(contact.Epsd2())
    twist = law(_contact(1e-5, (0.0, 0.0, 30.0)), _state(law), MATERIAL, DT)  # spin about the normal
    np.testing.assert_array_equal(twist.torque, 0.0)
    apart = law(_contact(-1e-6, (0.0, 30.0, 0.0)), _state(law, (0.0, 1e-6, 0.0)), MATERIAL, DT)
    np.testing.assert_array_equal(apart.torque, 0.0)
    np.testing.assert_array_equal(apart.state["rolling_torque"], 0.0)


def test_cdt_is_a_constant_torque_against_the_spin():
    """|M| = mu_r (kn dn) R* along -w, whatever |w|, with its part along n removed
    (rolling_model_cdt.h)."""
    law = contact.HertzHistory(contact.Cdt())
    assert law.state_sizes == {"history": 3}
    normal = np.array([0.0, 0.6, 0.8])
    for spin in ((0.0, 0.0, 1e-3), (0.0, 0.0, 40.0)):
        c = _contact(1e-5, spin, normal=tuple(normal))
        h = contact.hertz(c.overlap, c.normal, c.velocity, c.radius, c.mass, MATERIAL)
        size = float(MATERIAL.rolling_friction * h.kn * c.overlap * c.radius)
        w = np.asarray(spin) / np.linalg.norm(spin)
        expected = -size * (w - np.dot(w, normal) * normal)
        np.testing.assert_allclose(law(c, _state(law), MATERIAL, DT).torque, expected, rtol=1e-14)
    still = law(_contact(1e-5, (0.0, 0.0, 0.0)), _state(law), MATERIAL, DT)
    np.testing.assert_array_equal(still.torque, 0.0)


def test_rolling_friction_needs_a_model_and_models_are_named():
    with pytest.raises(ConfigError, match=r"material\.rolling_friction = 0\.05 needs a rolling model"):
        config_from_dict({"material": {"rolling_friction": 0.05}})
    with pytest.raises(ConfigError, match=r"wall\.rolling_friction = 0\.1 needs a rolling model"):
        config_from_dict({"wall": {"rolling_friction": 0.1}})
    with pytest.raises(ConfigError, match=r'material\.rolling_model = "epsd3".*"epsd2", "cdt"'):
        config_from_dict({"material": {"rolling_model": "epsd3"}})
    cfg = config_from_dict({"material": {"rolling_model": "cdt", "rolling_friction": 0.05}})
    assert cfg.wall.rolling_friction == 0.05  # [wall] keys default to [material]'s
    assert isinstance(law_of(cfg).rolling, contact.Cdt)
    assert (
        law_of(dataclasses.replace(cfg, material=dataclasses.replace(cfg.material, rolling_model="none"))).rolling
        is None
    )


def test_rolling_torques_conserve_angular_momentum():
    """Two touching beads spinning against each other, no gravity: the rolling torques are a
    couple (+M on one, -M on the other) and the contact forces are central plus tangential
    pairs, so the total angular momentum (spins and orbits) stays, to round-off."""
    from jaxchute import driver
    from jaxchute.chunk import trajectory
    from jaxchute.model import build, case_inputs

    config = validation._config(2, 1e-5, 0.9, 0.3, "float64", rolling_friction=0.1, rolling_model="epsd2")
    model = build(config)
    r = validation.RADIUS
    centre = np.array([0.0, -0.01, 0.5])
    position = [centre - [r * 0.999, 0, 0], centre + [r * 0.999, 0, 0]]  # overlapping by 3 um
    inflow = validation._inflow(position, [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    inputs = case_inputs(model, 0.0)._replace(gravity=np.zeros(3))
    # the beads' spins: set through a first state would need the driver's internals; instead
    # they are given the same speed along z in opposite directions, off-centre, so that their
    # contact rolls and twists (tangential force -> spins -> rolling torque)
    inflow = dataclasses.replace(inflow, velocity=np.array([[0.0, 0.05, 0.0], [0.0, -0.05, 0.0]]))
    (run,), _ = driver.run(model, [driver.Case(inputs, inflow)], observe=trajectory, last_step=2000)
    x, v, w = (np.asarray(run.series[k]) for k in ("position", "velocity", "spin"))
    mass = 2500.0 * 4 / 3 * np.pi * r**3
    inertia = 0.4 * mass * r**2
    angular = inertia * w.sum(axis=1) + mass * np.cross(x, v).sum(axis=1)
    assert np.abs(w).max() > 1.0  # the beads do spin
    scale = mass * r * 0.05  # the orbital angular momentum at the start
    assert np.abs(angular - angular[0]).max() <= 1e-12 * scale


def test_a_chute_run_carries_rolling_state_within_its_cap():
    """The small chute with epsd2 (mu_r 0.05): open contacts carry a rolling torque, none above
    the largest cap mu_r R* |Fn| any contact of the run could have had, and the resistance
    changes the flow (the same inflow without it ends elsewhere)."""
    from jaxchute import driver
    from jaxchute.config import load_config
    from jaxchute.insertion import make_inflow
    from jaxchute.model import build, case_inputs

    small = Path(__file__).resolve().parents[1] / "configs" / "small.toml"
    common = ['run.precision="float64"']  # 0.1 s: 150 beads on the floor, a few touching
    finals = {}
    for model_name in ("epsd2", "none"):
        mu_r = 0.05 if model_name == "epsd2" else 0.0
        config = load_config(
            small, [*common, f"material.rolling_model={model_name}", f"material.rolling_friction={mu_r}"]
        )
        model = build(config)
        (run,), _ = driver.run(model, [driver.Case(case_inputs(model, 30.0), make_inflow(config))], last_step=10000)
        finals[model_name] = run.state
    state = finals["epsd2"]
    pair, wall = np.asarray(state.pair["rolling_torque"]), np.asarray(state.wall["rolling_torque"])
    assert np.all(np.isfinite(pair)) and np.all(np.isfinite(wall))
    assert np.count_nonzero(np.linalg.norm(pair, axis=-1)) > 0 and np.count_nonzero(np.linalg.norm(wall, axis=-1)) > 0
    # a generous bound of every cap: mu_r R |Fn| with R the large bead's radius and |Fn| below
    # the weight of the whole bed (150 beads of at most 3 mm) times 100 for collisions
    mass = 2500.0 * np.pi / 6 * 0.003**3
    bound = 0.05 * 0.0015 * 100 * 150 * mass * 9.81
    assert np.abs(pair).max() < bound and np.abs(wall).max() < bound
    assert not np.array_equal(np.asarray(state.position), np.asarray(finals["none"].position))
