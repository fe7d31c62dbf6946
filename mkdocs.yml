# Documentation site: pip install -e ".[docs]" && mkdocs serve   (mkdocs build --strict in CI)
# Laid out as diffrax's and equinox's: mkdocs-material, mkdocstrings for the API pages.
site_name: qcar_jax
site_description: A differentiable JAX simulator of a nonlinear quarter-car active suspension under flatness-based control with GPI disturbance observers
repo_name: qcar_jax
strict: true
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/brightness-4
        name: light mode

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: "¤"
      toc_depth: 3
  - pymdownx.superfences
  - pymdownx.details

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/griffe_rst.py:RstRoles
            show_root_heading: false
            show_root_toc_entry: false
            show_source: false
            show_if_no_docstring: false
            members_order: source
            heading_level: 2
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model and the two schemes: model.md
  - Controllers: controllers.md
  - Roads: roads.md
  - Simulate and the Trajectory: simulate.md
  - Costs, objective, stability: costs.md
  - Tuning: tuning.md
  - Sweeps and Monte Carlo: sweeps.md
  - Multi-device and multi-host: multihost.md
  - Digital implementation: digital.md
  - Beyond the chapter: beyond.md
  - python-control interop: interop.md
  - How it integrates a stiff loop: integration.md
  - Claims vs measured: claims.md
  - Configuration reference: config_reference.md
  - Benchmarks:
      - Summary: benchmarks-summary.md
      - Full report: benchmarks.md
  - Studies:
      - Tuning results: tuning_results.md
      - Straight road joins, before and after: road_joins_before_after.md
      - Monte Carlo, sprung mass: mc_sprung_mass.md
      - Controller comparison: compare_controllers.md
      - A fixed-order controller tuned with qcar-jax tune: tune_fixed_order.md
      - Digital results: digital_results.md
      - Sensor bounds: sensor_bounds.md
      - A design you could build: buildable_design.md
      - The load-scheduled design (S2): buildable_scheduled.md
      - What the unknown mass costs (S2): mass_information.md
  - How it is tested: testing.md
  - Code layout: layout.md
  - API reference:
      - Top-level package: api/index.md
      - Car and poles: api/model.md
      - Roads: api/roads.md
      - simulate: api/simulate.md
      - Controller families: api/controllers.md
      - Baselines: api/baselines.md
      - Extended structure: api/extended.md
      - Digital implementation: api/digital.md
      - Costs: api/costs.md
      - Tuning objective: api/objective.md
      - Stability: api/stability.md
      - Pole placement: api/gains.md
      - Riccati: api/riccati.md
      - Scenarios: api/scenarios.md
      - Batched evaluation: api/evaluate.md
      - Tuning: api/tune.md
      - Sweeps: api/sweep.md
      - Sweep results as a table: api/tables.md
      - Parameters by name: api/params.md
      - H2 bound: api/h2bound.md
      - python-control interop: api/interop.md
      - Closed loop: api/closed_loop.md
      - Loop assembly: api/loop.md
      - Integrator: api/integrators.md
      - Comparing designs: api/compare.md
      - Configuration: api/config.md
      - Configuration schema: api/schema.md
      - Files: api/io.md
