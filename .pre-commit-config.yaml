# pre-commit install   (then these run on every commit; pre-commit run -a runs them on the whole tree)
# Local hooks: they use the ruff and mypy of the project's environment (pip install -e ".[dev]"),
# the same versions CI runs, and need no download.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --fix
        language: system
        types_or: [python, pyi, jupyter]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types_or: [python, pyi, jupyter]
      - id: mypy
        name: mypy torch_mpcrl
        entry: mypy
        language: system
        pass_filenames: false
        files: ^torch_mpcrl/
