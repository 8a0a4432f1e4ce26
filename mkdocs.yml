# The documentation site: pip install -e ".[docs]" && mkdocs build --strict (writes site/).
# Reports, benchmarks, the changelog and the CLI reference come from the repository's files
# through mkdocs_hooks.py, so the site cannot drift from them.
site_name: safeoc
site_description: Risk-averse hierarchical reinforcement learning with a learned variance of return
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: false
exclude_docs: |
  *.json
theme:
  name: material
  font: false  # system fonts: the site loads nothing from the network
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}
hooks:
  - mkdocs_hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
markdown_extensions:
  - admonition
  - tables
  - toc: {permalink: true}
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: info
    absolute_links: info
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - A tour of safeoc: tour.md
  - Tutorials:
      - The Python interface on Pendulum: tutorials/pendulum.md
      - The Python interface on the four rooms: tutorials/fourrooms.md
      - Your own environment: own-environment.md
      - A sweep on a Ray cluster: tutorials/ray.md
  - Sweeps: sweeps.md
  - Guide:
      - Tabular Safe Option-Critic: algorithm.md
      - The theory, checked: theory.md
      - Safe-PPOC: deep.md
      - Is the variance critic right?: critic-check.md
      - The four rooms: environment.md
      - The continuous four rooms: point-fourrooms.md
      - The risky MuJoCo tasks: risky-envs.md
      - Experiments as files: experiments.md
      - Architecture: architecture.md
  - Results:
      - The four rooms (Figs. 1-4): reports/fourrooms/report.md
      - Fig. 5 on MuJoCo: reports/mujoco/report.md
      - The critic study: reports/critic_study/report.md
      - The risky MuJoCo tasks: reports/risky_mujoco/report.md
      - Benchmarks: benchmarks.md
  - Reference:
      - Command line: cli.md
      - API: api.md
  - Changelog: changelog.md
