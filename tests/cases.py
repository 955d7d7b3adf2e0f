"""Cases several test modules share (imported as `cases`: pytest puts tests/ on the path)."""

from pathlib import Path

SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.toml"

# A tiny float64 case: 60 particles on the small chute cut to 9 cm with the insertion face at
# 7 cm, 2500 steps of 2e-5 s.
TINY = [
    'run.precision="float64"',
    "run.dt=2e-5",
    "run.t_end=0.05",
    "run.record_every=500",
    "chute.length=0.09",
    "chute.insertion_z=0.07",
    "insertion.n_particles=60",
]
