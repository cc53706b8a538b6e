site_name: taichi-quad
site_description: A differentiable quadrotor simulator in Taichi with PyTorch policies
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
  frames.py
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Simulator: simulator.md
  - Observation and action: contract.md
  - Training:
      - Training and presets: training.md
      - Exit statuses and run folders: exit-statuses.md
      - Data-parallel training: distributed.md
  - Evaluation: evaluation.md
  - Swarms: swarms.md
  - Odometry-free flight: odometry-free.md
  - Baselines: baselines.md
  - Gymnasium: gymnasium.md
  - Deployment: deployment.md
  - Benchmarks: benchmarks.md
  - Design: design.md
  - Notebooks: notebooks.md
  - Differences from the paper: differences.md
  - Shipped policies:
      - Experiments: experiments.md
      - single_agent: pretrained/single_agent.md
      - swarm: pretrained/swarm.md
      - no_odom: pretrained/no_odom.md
      - single_agent_legacy: pretrained/single_agent_legacy.md
  - API reference:
      - taichi_quad: api/taichi_quad.md
      - policies: api/policies.md
