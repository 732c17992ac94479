# The documentation site: mkdocs build --strict (tests/test_docs.py runs it; pip install -e ".[docs]").
site_name: ibvs_jax
site_description: A differentiable JAX simulator of direct image-based visual servoing for contour following.
docs_dir: docs
site_dir: site
exclude_docs: |
  _ext/
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn  # a link to a missing heading fails the strict build too

hooks:
  - docs/_ext/cli_help.py  # the command-line page's --help blocks, generated

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - Tutorials:
      - "1. Quick start": tutorials/quickstart.md
      - "2. Tune your gains": tutorials/tuning.md
      - "3. Monte Carlo robustness study": tutorials/monte_carlo.md
  - The model:
      - Scenario and defaults: scenario.md
      - Contour extraction: contour.md
      - PH spline: ph_spline.md
      - Feed rate and interpolator: feedrate.md
      - Camera and depth observer: camera_observer.md
      - Visual-loop controllers: controllers.md
      - Arm and joint loop: robot.md
      - Metrics: metrics.md
  - Using it:
      - Gradients, Monte Carlo and devices: monte_carlo.md
      - Gain tuning: tuning.md
      - Curvature schedules: schedules.md
      - Errors and faults: errors.md
      - Command line: cli.md
      - Cluster use: cluster.md
      - Speed: speed.md
  - Results:
      - Results and the paper's claims: results.md
  - Development: development.md
  - API reference:
      - api/index.md
      - ibvs_jax.sim: api/sim.md
      - ibvs_jax.batch: api/batch.md
      - ibvs_jax.stream: api/stream.md
      - ibvs_jax.cluster: api/cluster.md
      - ibvs_jax.metrics: api/metrics.md
      - ibvs_jax.contour: api/contour.md
      - ibvs_jax.ph_spline: api/ph_spline.md
      - ibvs_jax.feedrate: api/feedrate.md
      - ibvs_jax.interpolator: api/interpolator.md
      - ibvs_jax.camera: api/camera.md
      - ibvs_jax.observer: api/observer.md
      - ibvs_jax.controllers: api/controllers.md
      - ibvs_jax.robot: api/robot.md
      - ibvs_jax.checks: api/checks.md
      - ibvs_jax.tuning: api/tuning.md
      - ibvs_jax.schedules: api/schedules.md
      - ibvs_jax.plots: api/plots.md
      - ibvs_jax.camera_view: api/camera_view.md
      - ibvs_jax.runtime: api/runtime.md
      - ibvs_jax.reproduce: api/reproduce.md
      - ibvs_jax.studies: api/studies.md
      - ibvs_jax.cli: api/cli.md

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]  # the checkout's ibvs_jax, read statically (nothing is imported)
          options:
            docstring_style: google
            docstring_options:
              # Shapes and units are in the prose of each argument; the signatures carry few types.
              warn_missing_types: false
              warn_unknown_params: false  # "q, qd: (..., 2) rad, rad/s" documents two parameters at once
            extensions:
              - docs/_ext/griffe_rst.py:RstToMarkdown
            show_root_heading: false
            show_source: false
            members_order: source
            separate_signature: true
            show_signature_annotations: true
            heading_level: 2

markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - attr_list
  - tables
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true  # a missing included file fails the build

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
