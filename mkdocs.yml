site_name: parasim_jax
site_description: Parachute flight dynamics and parameter estimation in JAX
docs_dir: docs
# build/ is git-ignored
site_dir: build/site
# the hook's own source is not a page
exclude_docs: |
  *.py
  __pycache__/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.details

# benchmarks.md gets benchmarks/results/*.md inserted; the notebooks are served as files
hooks:
  - docs/gen_benchmarks.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model: model.md
  - How-tos:
      - Choose an optimiser: howto/choose-an-optimiser.md
      - Diagnose a flight: howto/diagnose-a-flight.md
      - Write an effect: howto/write-an-effect.md
      - Use a real log: howto/use-a-real-log.md
      - Fit a campaign of drops: howto/fit-a-campaign.md
  - The SPSA study in depth: study.md
  - Command-line tools and run folders: cli.md
  - API reference:
      - Simulation: api/simulate.md
      - Data: api/data.md
      - Estimation: api/estimate.md
      - Diagnosis: api/diagnose.md
      - Effects: api/effects.md
      - Real logs: api/logs.md
  - What the tests prove: testing.md
  - Architecture: architecture.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md

# strict builds fail on any broken link or anchor, not only on missing pages
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
