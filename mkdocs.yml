site_name: koopmpc
site_description: Koopman-operator modelling (Hankel DMD) and model predictive control of soft robots
docs_dir: docs
site_dir: docs/site
strict: true
nav:
  - Home: index.md
  - Installation: installation.md
  - Tutorial (the paper, step by step): tutorial.md
  - Theory in brief: theory.md
  - Model reduction: reduction.md
  - Architecture: architecture.md
  - The simulated arm: plant.md
  - Your own robot's data: own-data.md
  - Choosing the lifting (model selection): selection.md
  - Files and safety: files.md
  - Reproduction results: reproduction.md
  - Closed-loop control: closed_loop.md
  - Running on the robot's computer: embedded.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Data and observables: api/data.md
      - Fit and model: api/model.md
      - Spectral analysis: api/spectral.md
      - Control: api/control.md
      - Export to C: api/export.md
      - Estimation and loop: api/estimation.md
      - Simulated arm: api/plants.md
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
            heading_level: 2
            merge_init_into_class: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: ignore
    unrecognized_links: ignore
