# pre-commit install   (once per clone; `pip install -e ".[dev]"` brings pre-commit and ruff)
# Runs ruff's linter (with its safe fixes) and formatter on the staged files, using the
# [tool.ruff] settings of pyproject.toml.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
