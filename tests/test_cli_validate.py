"""`jaxchute validate`: the physics checks as a table, against theory and LIGGGHTS.

The full command takes ~40 s (seven engine runs); here it runs once on its hidden `--quick`
subset (the 1 m/s collision and a short 30-degree incline, ~15 s), and the full case list, the
tolerances and the exit status are checked with stand-ins for `jaxchute.validation`'s
collision and incline runs (its report, tolerances and cases are the real ones).
"""

import csv
import math
from pathlib import Path

import pytest

from jaxchute import validation
from jaxchute.cli import build_parser, main
from jaxchute.validation import ROLLING_INCLINES

REFERENCE = Path(__file__).resolve().parent / "data" / "liggghts"  # LIGGGHTS's runs (tests/data/README.md)


def _table_rows(stdout):
    return [line for line in stdout.splitlines() if line.startswith("| ") and not line.startswith(("| check", "| ---"))]


@pytest.mark.slow
def test_quick_validate(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    rc = main(["validate", "--quick", "--out", "checks", "--reference", str(REFERENCE)])
    out, err = capsys.readouterr()
    assert rc == 0, out + err
    rows = _table_rows(out)
    names = [row.split("|")[1].strip() for row in rows]
    assert names == [
        "collision 1 m/s (e 0.9, dt 1e-05 s): restitution",
        "collision 1 m/s (e 0.9, dt 1e-05 s): contact time (s)",
        "collision 1 m/s (e 0.9, dt 1e-05 s): momentum change (kg m/s)",
        "incline 30 deg, mu 0.3 (rolling, 0.05 s): acceleration (m/s^2)",
    ]
    # without the LIGGGHTS reference (tests/data/liggghts) the contact time has nothing to be
    # judged against ("n/a"); every check that can be made must pass
    have_reference = (REFERENCE / "collision.csv").is_file()
    verdicts = [row.rstrip().rsplit("|", 2)[-2].strip() for row in rows]
    assert verdicts == ["pass"] * 4 if have_reference else set(verdicts) <= {"pass", "n/a"}, out
    assert ("4 of 4 checks pass" if have_reference else "3 of 3 checks pass") in out
    assert "[1/2] collision 1 m/s" in err and "[2/2] incline 30 deg, mu 0.3" in err
    assert "Traceback" not in err

    with open(tmp_path / "checks" / "validation.csv", newline="") as f:
        records = list(csv.DictReader(f))
    assert [r["quantity"] for r in records] == ["restitution", "contact time", "momentum change", "acceleration"]
    assert all(r["result"] == "pass" or (not have_reference and r["result"] == "n/a") for r in records)
    restitution = records[0]
    assert float(restitution["theory"]) == 0.9
    assert float(restitution["jaxchute"]) == pytest.approx(0.9, rel=1e-2)
    if have_reference:  # judged against LIGGGHTS's results
        assert float(restitution["liggghts"]) == pytest.approx(0.90109536)
        assert float(restitution["rel_diff_liggghts"]) <= 1e-6
        assert records[3]["liggghts"] != ""
    md = (tmp_path / "checks" / "validation.md").read_text()
    assert (
        "| check | jaxchute | theory | LIGGGHTS |" in md
        and ("4 of 4 checks pass" if have_reference else "3 of 3 checks pass") in md
    )


def test_quick_is_hidden_and_arguments_parse(capsys):
    assert main(["validate", "--help"]) == 0
    help_text = capsys.readouterr().out
    assert "--out" in help_text and "--reference" in help_text and "--quick" not in help_text
    a = build_parser().parse_args(["validate", "--out", "d", "--reference", "ref", "--quick"])
    assert (a.out, a.reference, a.quick) == ("d", "ref", True)


def test_bad_arguments_fail_before_running(tmp_path, monkeypatch, capsys):
    def boom(*a, **k):
        raise AssertionError("must not run a check")

    _fake_validation(monkeypatch, collision=boom, incline=boom)
    monkeypatch.chdir(tmp_path)
    assert main(["validate", "--reference", "nowhere"]) == 2
    (tmp_path / "a_file").write_text("")
    assert main(["validate", "--out", "a_file"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2
    assert err[0].startswith("jaxchute: error: --reference nowhere")
    assert err[1].startswith("jaxchute: error: --out a_file")


# ---------------------------------------------------------------------------- the full list, faked

RADIUS = 0.0015
G = 9.81


def _collision(v_rel, dt=1e-5, restitution=0.9, friction=0.3, precision="float64"):
    return {
        "v_rel": v_rel,
        "dt": dt,
        "restitution": 0.9005 if restitution == 0.9 else 1.0,
        "contact_time": 3.9e-4,
        "hertz_contact_time": 3.85e-4,
        "kinetic_energy_before": 1e-5,
        "kinetic_energy_after": 1e-5 * (1 + 1e-6),
        "momentum_change": 0.0,
        "max_overlap": 1e-4,
    }


def _incline(
    angle_deg, friction=0.3, t_end=0.2, dt=1e-5, precision="float64", rolling_friction=0.0, rolling_model="none"
):
    theta = math.radians(angle_deg)
    mu_r = rolling_friction if rolling_model != "none" else 0.0
    rolls = friction >= 2 / 7 * math.tan(theta) + 5 / 7 * mu_r
    rolling = 5 / 7 * G * max(math.sin(theta) - mu_r * math.cos(theta), 0.0)
    sliding = G * (math.sin(theta) - friction * math.cos(theta))
    spin = 5 * friction * G * math.cos(theta) / (2 * RADIUS)
    return {
        "angle_deg": angle_deg,
        "friction": friction,
        "acceleration": rolling if rolls else sliding,
        "spin_acceleration": 0.0 if rolls else spin,
        "rolling": rolling,
        "sliding": sliding,
        "sliding_spin": spin,
        "rolls": rolls,
        "g": G,
    }


def _fake_validation(monkeypatch, collision=_collision, incline=_incline):
    monkeypatch.setattr(validation, "collision", collision)
    monkeypatch.setattr(validation, "incline", incline)


def _reference(tmp_path):
    """LIGGGHTS-like files that agree with the stand-in."""
    ref = tmp_path / "ref"
    ref.mkdir()
    with open(ref / "collision.csv", "w") as f:
        f.write("v_rel_nominal_mps,dt_s,e_measured,t_contact_s\n")
        for v in (0.1, 1, 3):
            f.write(f"{v},1e-07,0.9,3.8e-4\n{v},1e-05,0.9005,3.9e-4\n")
    with open(ref / "incline.csv", "w") as f:
        f.write("case,t_s,vz_mps\n")
        for angle, mu in ((15, 0.3), (30, 0.3), (30, 0.05)):
            a = _incline(angle, mu)["acceleration"]
            for k in range(1, 201):
                f.write(f"a{angle}_mu{mu}_prim,{k * 1e-3:.3f},{a * k * 1e-3!r}\n")
                f.write(f"a{angle}_mu{mu}_mesh,{k * 1e-3:.3f},0.0\n")
    with open(ref / "incline_rolling.csv", "w") as f:
        f.write("case,t_s,vz_mps\n")
        for model, angle, mu, mu_r in ROLLING_INCLINES:
            a = _incline(angle, mu, rolling_friction=mu_r, rolling_model=model)["acceleration"]
            for k in range(1, 201):
                f.write(f"{model}_a{angle}_mu{mu}_mur{mu_r},{k * 1e-3:.3f},{a * k * 1e-3!r}\n")
    return ref


def test_full_list_of_checks(tmp_path, monkeypatch, capsys):
    _fake_validation(monkeypatch)
    monkeypatch.chdir(tmp_path)
    rc = main(["validate", "--reference", str(_reference(tmp_path)), "--out", "v"])
    out, err = capsys.readouterr()
    assert rc == 0, out + err
    rows = _table_rows(out)
    assert len(rows) == 3 * 3 + 2 + 1 + 1 + 2 + len(ROLLING_INCLINES)
    for v in ("0.1", "1", "3"):
        assert sum(f"collision {v} m/s (e 0.9" in r for r in rows) == 3
    assert sum("elastic collision 1 m/s" in r for r in rows) == 2
    assert sum("incline 15 deg, mu 0.3 (rolling" in r for r in rows) == 1
    assert sum("incline 30 deg, mu 0.3 (rolling" in r for r in rows) == 1
    assert sum("incline 30 deg, mu 0.05 (sliding" in r for r in rows) == 2
    assert sum("incline 15 deg, mu 0.3, epsd2 mu_r 0.05 (rolling" in r for r in rows) == 1
    assert sum("incline 15 deg, mu 0.3, epsd2 mu_r 0.3 (at rest" in r for r in rows) == 1
    assert sum("incline 30 deg, mu 0.3, cdt mu_r 0.1 (rolling" in r for r in rows) == 1
    assert all(r.rstrip().endswith("| pass |") for r in rows)
    assert "20 of 20 checks pass" in out
    with open(tmp_path / "v" / "validation.csv", newline="") as f:
        records = list(csv.DictReader(f))
    assert len(records) == 20
    slopes = [r for r in records if r["quantity"] == "acceleration"]
    assert all(float(r["rel_diff_liggghts"]) < 1e-9 for r in slopes)  # LIGGGHTS's slope of vz
    assert [r["tol_theory"] for r in records[:3]] == ["0.01", "", "1e-15"]
    assert [r["tol_liggghts"] for r in records[:3]] == ["1e-06", "1e-06", ""]


def test_a_failed_check_exits_1(tmp_path, monkeypatch, capsys):
    def bad(v_rel, **kw):
        r = _collision(v_rel, **kw)
        if v_rel == 3.0 and kw.get("restitution", 0.9) == 0.9:
            r["restitution"] = 0.8  # 11 % below e: beyond the 1 % bound
        return r

    _fake_validation(monkeypatch, collision=bad)
    assert main(["validate", "--reference", str(_reference(tmp_path))]) == 1
    out = capsys.readouterr().out
    failed = [r for r in _table_rows(out) if "FAIL" in r]
    assert len(failed) == 1 and "collision 3 m/s" in failed[0] and "restitution" in failed[0]
    assert "19 of 20 checks pass; FAILED: collision 3 m/s" in out


def test_without_liggghts_only_theory_is_judged(tmp_path, monkeypatch, capsys):
    _fake_validation(monkeypatch)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["validate", "--reference", str(empty)]) == 0
    out, err = capsys.readouterr()
    assert "LIGGGHTS reference incomplete" in err
    rows = _table_rows(out)
    assert all(r.split("|")[4].strip() == "—" for r in rows)  # the LIGGGHTS column
    contact = [r for r in rows if "(e 0.9" in r and "contact time" in r]
    assert len(contact) == 3 and all(r.rstrip().endswith("| n/a |") for r in contact)
    assert "17 of 17 checks pass" in out
