site_name: torch_mpcrl
site_description: Reinforcement learning with MPC as the function approximator, in PyTorch
repo_name: torch_mpcrl
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  /runs/
  /results/_tables/
  *.py

theme:
  name: material
  font: false            # no Google Fonts: the site makes no request outside itself
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
  palette:
    - scheme: default

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - How-to:
      - Your own gymnasium env: how-to/gymnasium-env.md
      - Theta in the model: how-to/theta-in-model.md
      - A nonlinear MPC (SQP): how-to/nonlinear-mpc.md
      - The MPC layer in a torch model: how-to/mpc-layer.md
      - Ray and clusters: how-to/ray.md
      - Resume a run: how-to/resume.md
      - Choose the device: how-to/device.md
      - "Policy gradient (LSTD-DPG)": how-to/dpg.md
  - Reference:
      - Command line and run folder: cli.md
      - API: api.md
      - Choices the paper leaves open: choices.md
  - Results:
      - Overview: results/index.md
      - LQR (Table I): results/lqr.md
      - Cart pendulum (Table II): results/cartpole.md
      - Readings of the bound (30): results/readings.md
  - Speed and benchmarks:
      - Speed: speed.md
      - Benchmark log: benchmarks.md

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
      base_path: ["."]
      check_paths: true

extra_javascript:
  - javascripts/mathjax-config.js
  - assets/mathjax/tex-mml-chtml.js

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            filters: ["!^_", "!^extra_repr$"]
            docstring_style: numpy
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
