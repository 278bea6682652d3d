# The fmpc-shield documentation site: `make docs` builds it into site/ (not committed).
# Offline by construction: no web fonts (theme.font: false), no CDN (MathJax is copied from a
# pip package by docs/hooks/fmpc_docs.py), nothing fetched at view time (tests/test_docs_build.py, tests/test_docs.py).
site_name: fmpc-shield
site_description: Convex FMPC-CBF safety shields for reinforcement learning agents
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: true
exclude_docs: |
  hooks/
watch:  # mkdocs serve rebuilds the API reference when the code changes
  - fmpc_shield
  - envs
  - agents

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Environments:
      - envs/index.md
      - Ackermann car: envs/ackermann.md
      - Quadrotor: envs/quadrotor.md
      - Layout files: layouts.md
  - The shield: shield.md
  - Safe RL: safe-rl.md
  - "Use it with ...": use-with.md
  - Results:
      - results/index.md
      - Paper reproduction: results/paper.md
      - Safety: results/safety.md
      - Stress: results/stress.md
      - Speed: results/speed.md
      - Learning: results/learning.md
      - Certificate: results/certificate.md
      - Quadrotor: results/quadrotor.md
      - The alternatives: results/alternatives.md
      - Polygons and layouts: results/polygons.md
  - Design notes:
      - Architecture: design/architecture.md
      - The maths: design/math.md
      - Safety argument: design/safety.md
      - Braking backup: design/braking.md
      - The quadrotor: design/quadrotor.md
      - Solvers: design/solvers.md
      - Stack notes: design/stack-notes.md
  - Contributing: contributing.md
  - API reference: api.md
  - Changelog: changelog.md

extra:
  generator: false

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      accent: indigo

hooks:
  - docs/hooks/fmpc_docs.py

extra_css:
  - stylesheets/extra.css  # wide tables and code blocks scroll inside the page

extra_javascript:
  - assets/mathjax-config.js
  - assets/mathjax/tex-svg.js

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [build/api-src]  # the installed layout (docs/hooks/fmpc_docs.py)
          options:
            docstring_style: google
            docstring_section_style: table
            heading_level: 3
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_bases: true
            filters: ["!^_"]

validation:
  nav:
    omitted_files: info
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
