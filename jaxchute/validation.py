"""The checks with known answers of docs/physics.md, run through the same driver as every run.

    collision(v_rel)        head-on collision of two 3 mm spheres: restitution, contact time
    incline(angle, mu)      a 3 mm sphere on the chute floor: acceleration down the slope
    report_cases(quick, references), markdown(rows), summary(rows), write_report(out, rows, ...)
                            `jaxchute validate`: the checks as rows against theory and LIGGGHTS

Both run the driver (driver.py: Verlet, contact law, walls, history, as every run) on
hand-placed particles inside the chute, far from any wall they should not touch, in float64
unless asked otherwise, recording every step.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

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


def _trajectory(model, inflow, gravity, n_steps, config=None):
    """Positions, velocities, spins and forces after every step (n_steps, N, 3): a driver run
    that records every step (chunk.trajectory); `config`: a case's contact properties and mesh
    rates (model.case_inputs; default the model's own)."""
    inputs = case_inputs(model, 0.0, config)._replace(gravity=np.asarray(gravity, model.dtype))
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


# --------------------------------------------------------------------------------------------
# The report of `jaxchute validate`: the checks above (the cases and tolerances of
# tests/test_physics.py) as rows against theory and LIGGGHTS's runs, one table.
# --------------------------------------------------------------------------------------------

FIELDS = (
    "check",
    "quantity",
    "unit",
    "jaxchute",
    "theory",
    "liggghts",
    "rel_diff_theory",
    "rel_diff_liggghts",
    "tol_theory",
    "tol_liggghts",
    "result",
)
RESTITUTION = 0.9
# The rolling-resistance inclines of `validate` (model, angle, mu, mu_r): LIGGGHTS's runs of
# tests/data/liggghts/decks/in.incline_rolling (run_incline_rolling.sh) give incline_rolling.csv.
ROLLING_INCLINES = (
    ("epsd2", 15, 0.3, 0.05),
    ("epsd2", 30, 0.3, 0.1),
    ("epsd2", 15, 0.3, 0.3),
    ("cdt", 15, 0.3, 0.05),
    ("cdt", 30, 0.3, 0.1),
)
QUICK_INCLINE_T_END = 0.05  # s
# Over --quick's short incline (fit from t_end/4 = 12.5 ms) the sphere's settling bounce is not
# yet damped out; jaxchute's fit samples it every step, LIGGGHTS's file every 1 ms, which moves
# the two slopes apart by ~1e-4. The full check (fits from 50 ms) holds them to 1e-6.
QUICK_INCLINE_LIGGGHTS_TOL = 1e-3


def reference_dir() -> Path | None:
    """LIGGGHTS's reference runs of a source checkout (tests/data/liggghts, tests/data/README.md),
    beside the package or under the working directory; None where neither has them."""
    repository = Path(__file__).resolve().parents[1]
    for base in (repository, Path.cwd().resolve()):
        path = base / "tests" / "data" / "liggghts"
        if (path / "collision.csv").is_file():
            return path
    return None


REFERENCE_FILES = ("collision.csv", "incline.csv", "incline_rolling.csv")
"""LIGGGHTS's results that the checks compare with (tests/data/liggghts/README.md)."""


def read_reference(ref: Path | None, name: str) -> list[dict] | None:
    """The rows of LIGGGHTS's `name` in `ref`, None where it is missing."""
    if ref is None or not (ref / name).is_file():
        return None
    with open(ref / name, newline="") as f:
        return list(csv.DictReader(f))


def check_row(
    check, quantity, unit, value, theory=None, tol_theory=None, liggghts=None, tol_liggghts=None, scale=None
) -> dict:
    """One row: relative differences (to |theory| and |liggghts|, or both to `scale` where the
    expected value is 0) and the result (pass: every comparison that can be made is within its
    tolerance; n/a: none can)."""
    value = float(value)
    rel_theory = None if theory is None else abs(value - theory) / (abs(theory) if scale is None else scale)
    rel_liggghts = None if liggghts is None else abs(value - liggghts) / (abs(liggghts) if scale is None else scale)
    judged = [
        (r, tol)
        for r, tol in ((rel_theory, tol_theory), (rel_liggghts, tol_liggghts))
        if r is not None and tol is not None
    ]
    result = "n/a" if not judged else ("pass" if all(r <= tol for r, tol in judged) else "FAIL")
    return {
        "check": check,
        "quantity": quantity,
        "unit": unit,
        "jaxchute": value,
        "theory": theory,
        "liggghts": liggghts,
        "rel_diff_theory": rel_theory,
        "rel_diff_liggghts": rel_liggghts,
        "tol_theory": tol_theory if theory is not None else None,
        "tol_liggghts": tol_liggghts if liggghts is not None else None,
        "result": result,
    }


def collision_rows(v_rel, reference) -> list[dict]:
    """The head-on collision at v_rel (m/s): restitution, contact time, momentum change."""
    dt = 1e-5
    r = collision(v_rel, dt=dt)
    tol = TOLERANCES
    row = next(
        (
            x
            for x in reference or ()
            if math.isclose(float(x["v_rel_nominal_mps"]), v_rel) and math.isclose(float(x["dt_s"]), dt)
        ),
        None,
    )
    name = f"collision {v_rel:g} m/s (e {RESTITUTION:g}, dt {dt:g} s)"
    mass = 2500.0 * 4 / 3 * math.pi * RADIUS**3
    return [
        # tolerances: TOLERANCES, where each is justified
        check_row(
            name,
            "restitution",
            "",
            r["restitution"],
            RESTITUTION,
            tol["restitution_vs_theory"],
            None if row is None else float(row["e_measured"]),
            tol["collision_vs_liggghts"],
        ),
        check_row(
            name,
            "contact time",
            "s",
            r["contact_time"],
            None,
            None,
            None if row is None else float(row["t_contact_s"]),
            tol["collision_vs_liggghts"],
        ),
        # each pair force is computed once, added to one particle and subtracted from the other
        check_row(name, "momentum change", "kg m/s", r["momentum_change"], 0.0, 1e-15, scale=mass * v_rel),
    ]


def elastic_rows() -> list[dict]:
    """The elastic, frictionless collision: contact time against Hertz, energy kept."""
    r = collision(1.0, dt=1e-6, restitution=1.0, friction=0.0)
    name = "elastic collision 1 m/s (e 1, mu 0, dt 1e-06 s)"
    tol = TOLERANCES
    return [
        check_row(name, "contact time", "s", r["contact_time"], r["hertz_contact_time"], tol["contact_time_vs_hertz"]),
        check_row(
            name,
            "kinetic energy after",
            "J",
            r["kinetic_energy_after"],
            r["kinetic_energy_before"],
            tol["elastic_energy"],
        ),
    ]


def incline_case(angle, mu, mu_r=0.0, model="none") -> str:
    """The case name of LIGGGHTS's rows (incline.csv; incline_rolling.csv with a rolling model)."""
    return f"a{angle:g}_mu{mu:g}_prim" if model == "none" else f"{model}_a{angle:g}_mu{mu:g}_mur{mu_r:g}"


def incline_rows(angle, mu, reference, t_end=0.2, tol_liggghts=None, mu_r=0.0, model="none") -> list[dict]:
    r = incline(angle, mu, t_end=t_end, rolling_friction=mu_r, rolling_model=model)
    tol = TOLERANCES
    tol_liggghts = tol["incline_vs_liggghts"] if tol_liggghts is None else tol_liggghts
    rolls = bool(r["rolls"])
    liggghts = None
    rows = [x for x in reference or () if x["case"] == incline_case(angle, mu, mu_r, model)]
    if rows:
        t = np.array([float(x["t_s"]) for x in rows])
        vz = np.array([float(x["vz_mps"]) for x in rows])
        # the window of jaxchute's own fit: t > t_end/4 (t > 0.05 s for the full 0.2 s)
        late = (t > t_end / 4) & (t <= t_end + 1e-12)
        if late.sum() >= 2:
            liggghts = float(np.polyfit(t[late], vz[late], 1)[0])
    motion = ("rolling" if r["rolling"] > 0 else "at rest") if rolls else "sliding"
    resistance = "" if model == "none" else f", {model} mu_r {mu_r:g}"
    name = f"incline {angle:g} deg, mu {mu:g}{resistance} ({motion}, {t_end:g} s)"
    theory = r["rolling"] if rolls else r["sliding"]
    if theory > 0:
        row = check_row(
            name,
            "acceleration",
            "m/s^2",
            r["acceleration"],
            float(theory),
            tol["incline_vs_theory"],
            liggghts,
            tol_liggghts,
        )
    else:  # held by rolling resistance: both differences relative to the free g sin(theta)
        scale = float(r["g"] * math.sin(math.radians(angle)))
        tol_rest = tol["incline_at_rest"]
        row = check_row(name, "acceleration", "m/s^2", r["acceleration"], 0.0, tol_rest, liggghts, tol_rest, scale)
    out = [row]
    if not rolls:
        out.append(
            check_row(
                name,
                "spin acceleration",
                "rad/s^2",
                r["spin_acceleration"],
                float(r["sliding_spin"]),
                tol["incline_vs_theory"],
            )
        )
    return out


def _cell(x, fmt) -> str:
    return "—" if x is None else format(x, fmt)


def markdown(rows) -> str:
    """The rows as one markdown table."""
    lines = [
        "| check | jaxchute | theory | LIGGGHTS | rel. diff theory | rel. diff LIGGGHTS | "
        "tolerance theory / LIGGGHTS | result |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        unit = f" ({r['unit']})" if r["unit"] else ""
        lines.append(
            f"| {r['check']}: {r['quantity']}{unit} | {_cell(r['jaxchute'], '.7g')} | "
            f"{_cell(r['theory'], '.7g')} | {_cell(r['liggghts'], '.7g')} | "
            f"{_cell(r['rel_diff_theory'], '.1e')} | {_cell(r['rel_diff_liggghts'], '.1e')} | "
            f"{_cell(r['tol_theory'], 'g')} / {_cell(r['tol_liggghts'], 'g')} | {r['result']} |"
        )
    return "\n".join(lines)


def report_cases(quick: bool, references: dict) -> list[tuple[str, Callable[[], list[dict]]]]:
    """`jaxchute validate`'s checks in order: (label, the call that runs one and returns its rows),
    against the LIGGGHTS rows of `references` (name -> rows or None, :data:`REFERENCE_FILES`);
    `quick`: the 1 m/s collision and a short 30-degree incline only."""
    collisions, inclines, rolling = (references[name] for name in REFERENCE_FILES)
    if quick:
        return [
            ("collision 1 m/s", lambda: collision_rows(1.0, collisions)),
            (
                "incline 30 deg, mu 0.3",
                lambda: incline_rows(
                    30, 0.3, inclines, t_end=QUICK_INCLINE_T_END, tol_liggghts=QUICK_INCLINE_LIGGGHTS_TOL
                ),
            ),
        ]
    cases = [(f"collision {v:g} m/s", lambda v=v: collision_rows(v, collisions)) for v in (0.1, 1.0, 3.0)]
    cases.append(("elastic collision 1 m/s", elastic_rows))
    cases += [
        (f"incline {a:g} deg, mu {mu:g}", lambda a=a, mu=mu: incline_rows(a, mu, inclines))
        for a, mu in ((15, 0.3), (30, 0.3), (30, 0.05))
    ]
    cases += [
        (
            f"incline {a:g} deg, mu {mu:g}, {model} mu_r {mu_r:g}",
            lambda a=a, mu=mu, mu_r=mu_r, model=model: incline_rows(a, mu, rolling, mu_r=mu_r, model=model),
        )
        for model, a, mu, mu_r in ROLLING_INCLINES
    ]
    return cases


def summary(rows) -> str:
    """One line: how many of the judged checks pass, and which failed."""
    failed = [r for r in rows if r["result"] == "FAIL"]
    judged = [r for r in rows if r["result"] != "n/a"]
    return f"{len(judged) - len(failed)} of {len(judged)} checks pass" + (
        f"; FAILED: {', '.join(r['check'] + ': ' + r['quantity'] for r in failed)}" if failed else ""
    )


def write_report(out: Path, rows, quick: bool, reference: Path | None) -> None:
    """out/validation.md (the table and its summary) and out/validation.csv (one row per check,
    the columns of :data:`FIELDS`, floats as repr)."""
    out.mkdir(parents=True, exist_ok=True)
    source = str(reference) if reference is not None else "not found"
    (out / "validation.md").write_text(
        "# jaxchute validate\n\n"
        f"The physics checks of docs/physics.md{' (quick subset)' if quick else ''}, in "
        "float64 through the engine's own step, against theory and LIGGGHTS 3.8 "
        f"(reference: {source}). Relative differences are to |theory| (to m v_rel for the "
        "momentum change) and to LIGGGHTS's value.\n\n"
        f"{markdown(rows)}\n\n{summary(rows)}\n",
        encoding="utf-8",
    )
    with open(out / "validation.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS, lineterminator="\n")
        writer.writeheader()
        for r in rows:
            writer.writerow(
                {k: "" if r[k] is None else (repr(r[k]) if isinstance(r[k], float) else r[k]) for k in FIELDS}
            )
