# pre-commit hooks: `pip install pre-commit && pre-commit install` (then they run on every commit;
# `pre-commit run --all-files` checks the whole tree). Lint and format settings: [tool.ruff] in pyproject.toml.
repos:
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v5.0.0
    hooks:
      - id: check-added-large-files  # results, caches and weights stay out of git
        args: ["--maxkb=1000"]
      - id: check-merge-conflict
      - id: check-yaml
      - id: check-toml
      - id: end-of-file-fixer
      - id: trailing-whitespace
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        args: ["--fix"]
      - id: ruff-format
