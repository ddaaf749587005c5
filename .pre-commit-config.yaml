# Local hooks: they run the tools of the test extra (`pip install -e ".[test]"`), so the
# versions are the ones CI uses. Install once with `pre-commit install`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (derive/ and the engine, configured in pyproject.toml)
        entry: mypy
        language: system
        pass_filenames: false
        files: ^(derive|halfcar_opt/engine)/.*\.py$
      - id: derive-check
        name: generated/ matches the specs (python -m halfcar_opt derive --check)
        entry: python -m halfcar_opt derive --check
        language: system
        pass_filenames: false
        files: ^(derive/|generated/)
