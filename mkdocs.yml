# The documentation site: `make docs` (mkdocs build --strict) writes it to site/.
# --strict turns every warning into a failure: a broken link between pages, a reference to an
# API object that does not exist, or a docstring that does not parse.
site_name: dipctl
site_description: Explicit MPC vs LQR for the double inverted pendulum on a cart
docs_dir: docs
site_dir: site
theme:
  name: mkdocs          # the built-in theme: no theme package to install or keep up with
nav:
  - Home: index.md
  - The model: model.md
  - Scenario files: scenario-format.md
  - Reproducing the study: reproduction.md
  - Constraints: constraints.md
  - Using dipctl in CI: ci.md
  - Beyond one machine (Dask): distributed.md
  - Cache format: cache-format.md
  - Trajectory files: trajectory-format.md
  - Benchmarks: benchmarks.md
  - Python API: api.md
validation:
  # A link to a page or file that is not there fails the build (strict).
  links:
    not_found: warn
    anchors: warn
hooks:
  - mkdocs_hooks.py   # links to repository files outside docs/
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 3
            members_order: source
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
