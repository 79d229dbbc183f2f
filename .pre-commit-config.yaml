# The same checks as .ci/run, before each commit: `pip install pre-commit && pre-commit install`.
# Local hooks calling the virtual environment's own ruff and mypy (the versions the dev extra pins, and no
# download of hook environments, so this works offline). Settings are in pyproject.toml.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types_or: [python, pyi]
        files: ^(src|tests|benchmarks|scripts)/
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check
        language: system
        types_or: [python, pyi]
        files: ^(src|tests|benchmarks|scripts)/
      - id: mypy
        name: mypy
        # the whole package (files = src/physiopose in pyproject.toml), as CI runs it, not the changed files alone
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types_or: [python, pyi]
        files: ^src/physiopose/
