"""Seeded fuzz of the one-line contract: several hundred bad configs and arguments, each refused
with exit status 2 and one line ``jaxchute: error: ...`` on stderr that names the key (or flag)
and says what is allowed, no traceback, nothing simulated and jax never imported.

Every value generated is bad by construction (wrong type, out of its key's range, not finite,
unknown key or section, or an argument argparse or the CLI refuses), so a case that would run
fails the test. The CLI runs in-process (main()), with the engine, sweep and optimiser replaced
by stand-ins that fail if called: the whole file runs in a few seconds.
"""

import contextlib
import io
import math
import sys
import types

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from jaxchute.cli import main  # noqa: E402
from jaxchute.config import (  # noqa: E402
    BOOL,
    INT,
    OPTIONAL_VEC3,
    PAIR,
    REAL,
    SCHEMA,
    STR,
    STRS,
    VEC3,
    OneOf,
    Range,
    _toml_value,
)


def _fuzz(n: int):
    """Seeded (derandomized), n examples, no example database, no deadline."""
    return settings(
        derandomize=True,
        deadline=None,
        database=None,
        max_examples=n,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture],
    )


COMMANDS = ("run", "sweep", "optimise", "export-liggghts")


def _refuse_simulation(*args, **kwargs):
    raise AssertionError("a bad input reached the simulation")


@contextlib.contextmanager
def _no_simulation():
    """The heavy modules replaced by stand-ins that fail if anything calls them."""
    fakes = {
        "jaxchute.engine": types.SimpleNamespace(simulate=_refuse_simulation),
        "jaxchute.sweep": types.SimpleNamespace(run_cases=_refuse_simulation),
        "jaxchute.optimise": types.SimpleNamespace(optimise=_refuse_simulation),
        "jaxchute.distributed": types.SimpleNamespace(initialize=_refuse_simulation, share=_refuse_simulation),
        "jaxchute.liggghts": types.SimpleNamespace(write_deck=_refuse_simulation, CASE="", MESHES=()),
    }
    with pytest.MonkeyPatch.context() as mp:
        for name, fake in fakes.items():
            mp.setitem(sys.modules, name, fake)
        yield


def _refused(argv, *parts, tmp_out):
    """main(argv) refuses in one line naming every part; returns the line."""
    had_jax = "jax" in sys.modules
    err, out = io.StringIO(), io.StringIO()
    if "--out" not in argv and argv and argv[0] in COMMANDS:
        argv = [*argv, "--out", tmp_out]
    with _no_simulation(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main(argv)
        except SystemExit as e:  # pragma: no cover - main() must return, not exit
            rc = e.code
    text = err.getvalue()
    lines = text.strip().splitlines()
    assert rc == 2, (argv, rc, text)
    assert "Traceback" not in text, text
    assert len(lines) == 1, (argv, text)
    assert lines[0].startswith("jaxchute: error: "), lines[0]
    for part in parts:
        assert part in lines[0], (part, lines[0])
    assert had_jax or "jax" not in sys.modules, "jax imported for a bad input"
    return lines[0]


# ------------------------------------------------------------------------------ bad config values


def _outside(check, integers: bool):
    """Values of the right type outside a Range."""
    make = st.integers if integers else (lambda **k: st.floats(allow_nan=False, **k))
    parts = []
    if check.lo is not None:
        lo = math.ceil(check.lo) if integers else check.lo
        if integers:
            parts.append(make(max_value=lo - (0 if not check.lo_inclusive else 1), min_value=-(2**62)))
        else:
            parts.append(make(max_value=lo, exclude_max=check.lo_inclusive))
    if check.hi is not None:
        if integers:
            parts.append(make(min_value=math.floor(check.hi) + (1 if check.hi_inclusive else 0), max_value=2**62))
        else:
            parts.append(make(min_value=check.hi, exclude_min=check.hi_inclusive))
    return st.one_of(parts)


_NOT_A_NUMBER = st.one_of(
    st.text(max_size=8),
    st.booleans(),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.sampled_from("ab"), st.integers(), min_size=1, max_size=1),
)


def _bad_values(spec):
    """Values that fail this key's own kind or check."""
    kind, check = spec.kind, spec.check
    if kind is REAL:
        bad = [_NOT_A_NUMBER, st.sampled_from([math.nan, math.inf, -math.inf])]
        if isinstance(check, Range):
            bad.append(_outside(check, integers=False))
    elif kind is INT:
        bad = [_NOT_A_NUMBER, st.floats(allow_nan=True)]
        if isinstance(check, Range):
            bad.append(_outside(check, integers=True))
    elif kind is STR:
        bad = [st.integers(), st.floats(allow_nan=False), st.booleans(), st.lists(st.text(max_size=3), max_size=2)]
        if isinstance(check, OneOf):
            bad.append(st.text(max_size=12).filter(lambda v: v not in check.values))
    elif kind in (VEC3, PAIR):
        n = 3 if kind is VEC3 else 2
        numbers = st.floats(allow_nan=False, allow_infinity=False, width=32)
        bad = [
            st.lists(numbers, max_size=5).filter(lambda v: len(v) != n),
            _NOT_A_NUMBER.filter(lambda v: not isinstance(v, list)),
            st.lists(st.text(max_size=2), min_size=n, max_size=n),
            st.lists(st.sampled_from([math.nan, math.inf]), min_size=n, max_size=n),
        ]
        if kind is PAIR:
            bad.append(st.tuples(numbers, numbers).filter(lambda p: not p[0] < p[1]).map(list))
    elif kind is OPTIONAL_VEC3:  # [] or 3 numbers: any other length, no list, strings, non-finite
        numbers = st.floats(allow_nan=False, allow_infinity=False, width=32)
        bad = [
            st.lists(numbers, min_size=1, max_size=5).filter(lambda v: len(v) != 3),
            _NOT_A_NUMBER.filter(lambda v: not isinstance(v, list)),
            st.lists(st.text(max_size=2), min_size=3, max_size=3),
            st.lists(st.sampled_from([math.nan, math.inf]), min_size=3, max_size=3),
        ]
    elif kind is BOOL:
        bad = [st.integers(), st.floats(allow_nan=False), st.text(max_size=5), st.lists(st.booleans(), max_size=2)]
    elif kind is STRS:
        bad = [
            st.lists(st.integers(), min_size=1, max_size=3),
            st.integers(),
            st.floats(allow_nan=False),
            st.text(max_size=5),
            st.booleans(),
        ]
    else:  # pragma: no cover - a new kind needs its bad values here
        raise AssertionError(f"no bad values for {kind.description}")
    return st.one_of(bad)


_KEYS = [(section, key, spec) for section, keys in SCHEMA.items() for key, spec in keys.items()]


@st.composite
def bad_override(draw):
    section, key, spec = draw(st.sampled_from(_KEYS))
    if (section, key) == ("insertion", "replay"):
        value = "no_such_" + draw(st.text("abcxyz_", min_size=1, max_size=8)) + ".csv"
    elif (section, key) == ("analysis", "large_species"):
        value = draw(st.text(min_size=1, max_size=8).filter(lambda v: v not in ("small", "large")))
    else:
        value = draw(_bad_values(spec))
    if section == "species":  # an entry chosen by index or by name; messages name the index
        selector = draw(st.sampled_from(["0", "1", "small", "large"]))
        dotted = f"species.{selector}.{key}"
        named = f"species.{ {'small': '0', 'large': '1'}.get(selector, selector) }.{key}"
    else:
        dotted = named = f"{section}.{key}"
    return f"{dotted}={_toml_value(value)}", named


@_fuzz(400)
@given(st.sampled_from(COMMANDS), bad_override())
def test_bad_config_values_are_one_line(tmp_path_factory, command, override):
    text, named = override
    out = str(tmp_path_factory.getbasetemp() / "fuzz.h5")
    line = _refused(
        [command, "--set", text],
        named,
        tmp_out=out if command != "export-liggghts" else str(tmp_path_factory.getbasetemp() / "deck"),
    )
    assert "allowed" in line


@_fuzz(150)
@given(
    st.sampled_from(COMMANDS),
    st.sampled_from(list(SCHEMA)),
    st.from_regex(r"[a-z_]{1,12}", fullmatch=True),
    st.integers(0, 9),
)
def test_unknown_keys_and_sections_are_one_line(tmp_path_factory, command, section, key, value):
    out = str(tmp_path_factory.getbasetemp() / ("deck" if command == "export-liggghts" else "fuzz.h5"))
    if section == "species":
        key = "nokey_" + key
        _refused([command, "--set", f"species.0.{key}={value}"], f"species.0.{key}", tmp_out=out)
    elif key in SCHEMA[section]:
        _refused([command, "--set", f"no_{section}.{key}={value}"], f"no_{section}", "allowed", tmp_out=out)
    else:
        _refused([command, "--set", f"{section}.{key}={value}"], f"{section}.{key}", "allowed", tmp_out=out)


# ------------------------------------------------------------------------------ bad arguments

_NOT_FLOAT = st.text("abc-+.,eE ", min_size=1, max_size=6).filter(lambda t: _no_float(t))


def _no_float(text):
    try:
        float(text)
    except ValueError:
        return True
    return False


@st.composite
def bad_argument(draw):
    """(argv, the flag the message must name)."""
    choice = draw(st.integers(0, 7))
    if choice == 0:
        return ["run", "--angle", draw(_NOT_FLOAT)], "--angle"
    if choice == 1:  # a list with an empty entry: "15,,30", ",15", "15,"
        items = draw(st.lists(st.integers(0, 90).map(str), min_size=1, max_size=4))
        at = draw(st.integers(0, len(items)))
        return ["sweep", "--angles", ",".join(items[:at] + [""] + items[at:])], "--angles"
    if choice == 2:
        return ["sweep", "--seeds", draw(_NOT_FLOAT.filter(lambda t: t.strip(", ")))], "--seeds"
    if choice == 3:
        lo, hi = draw(st.integers(0, 90)), draw(st.integers(0, 90))
        return ["optimise", "--bounds", f"{max(lo, hi)},{min(lo, hi)}"], "--bounds"
    if choice == 4:
        return ["optimise", "--steps", str(draw(st.integers(-1000, 0)))], "--steps"
    if choice == 5:
        return ["sweep", "--batch-size", draw(st.one_of(st.integers(-50, 0).map(str), _NOT_FLOAT))], "--batch-size"
    if choice == 6:
        flag = "--" + draw(
            st.from_regex(r"[a-z]{3,9}", fullmatch=True).filter(
                lambda f: (
                    f
                    not in (
                        "angle",
                        "seed",
                        "out",
                        "set",
                        "angles",
                        "seeds",
                        "init",
                        "bounds",
                        "steps",
                        "figures",
                        "overwrite",
                        "distributed",
                        "time",
                        "reference",
                        "quick",
                    )
                )
            )
        )
        return [draw(st.sampled_from(COMMANDS)), flag], flag
    command = draw(
        st.from_regex(r"[a-z][a-z-]{0,10}", fullmatch=True).filter(
            lambda c: c not in ("run", "sweep", "optimise", "optimize", "plot", "export-liggghts", "validate")
        )
    )
    return [command], command


@_fuzz(200)
@given(bad_argument())
def test_bad_arguments_are_one_line(tmp_path_factory, case):
    argv, flag = case
    _refused(argv, flag, tmp_out=str(tmp_path_factory.getbasetemp() / "fuzz.h5"))
