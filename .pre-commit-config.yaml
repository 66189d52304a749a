# pre-commit install  (the hooks run the same checks as tests/test_lint.py and CI)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v5.0.0
    hooks:
      - id: check-yaml
      - id: check-toml
      - id: end-of-file-fixer
        exclude: ^(openapi/openapi\.json|toothseg_service/viewer/vendor/)
      - id: trailing-whitespace
        exclude: ^(openapi/openapi\.json|toothseg_service/viewer/vendor/)
  - repo: local
    hooks:
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: layering
        name: layering (tests/test_architecture.py)
        entry: .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_architecture.py
        language: system
        pass_filenames: false
        files: ^(toothseg|toothseg_jobs|toothseg_service|toothseg_worker)/
