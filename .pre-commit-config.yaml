# `.venv/bin/pre-commit install` once (after `make install`); then every `git commit` runs these on the
# staged files. Local hooks: they run the tools pinned in requirements.lock from .venv, so nothing is
# fetched and the versions match `make lint`. `pre-commit run --all-files` checks the whole tree.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff (lint + import order, pyproject.toml [tool.ruff])
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      # The source notebooks carry no outputs (papermill writes executed copies to runs/; the committed
      # record of executed notebooks lives in figures/<preset>/notebooks/ and is not stripped).
      # --keep-id keeps the cell ids stable, so a clean notebook is left byte for byte as it is.
      - id: nbstripout
        name: nbstripout (notebooks/*.ipynb without outputs)
        entry: .venv/bin/nbstripout --keep-id
        language: system
        files: ^notebooks/.*\.ipynb$
      # The package's types, on demand: `pre-commit run mypy --hook-stage manual` (`make lint` runs it too).
      - id: mypy
        name: mypy (cmtouch/)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
        stages: [manual]
