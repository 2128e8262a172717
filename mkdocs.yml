site_name: omm-pem
site_description: Object Motion Module and Pose Ensemble Module for bimanual manipulation forecasting
strict: true
docs_dir: docs
exclude_docs: |
  scripts/
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 3
nav:
  - Home: index.md
  - Concepts: concepts.md
  - Modules: modules.md
  - Reference model: model.md
  - Data:
      - Overview: data.md
      - Synthetic kitchen: data_synthetic.md
      - KIT MoCap: data_kit_mocap.md
      - KIT RGBD: data_kit_rgbd.md
      - Windows and batches: data_windows.md
  - Adapters: adapters.md
  - Metrics and protocol: metrics.md
  - Training: training.md
  - CLI: cli.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - FAQ: faq.md
  - API: api.md
