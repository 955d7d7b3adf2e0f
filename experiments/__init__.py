"""The project's research scripts (not part of the installed package): experiments/README.md.

Run each from the repository root as a module, e.g. ``python -m experiments.tools.bench``.
"""
