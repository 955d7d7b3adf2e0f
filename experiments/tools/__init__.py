"""Reusable tools: benchmarks, profilers, cross-checks against LIGGGHTS and LAMMPS, the golden
records and the committed meshes; rerun them whenever the code changes."""
