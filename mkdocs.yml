site_name: lgssm-ppl
site_description: Robust generative latent dynamics from images with heteroscedastic uncertainty (Limoyo et al., RA-L 2020), as a Pyro model, with latent MPC and MCAP logs.
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

hooks:
  # writes every `lgssm` subcommand's --help into reference/cli.md at build time
  - docs/hooks/cli_reference.py
  # writes the benchmark scripts' docstrings into reference/benchmarks.md
  - docs/hooks/bench_reference.py

exclude_docs: |
  hooks/
  scripts/

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # parameters documented in one line ("encoder, decoder: ...") and the
            # annotations the signatures carry are shown as they are, without warnings
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            extensions:
              - docs/scripts/griffe_roles.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - The model: concepts/model.md
      - "Alpha: weighing each frame": concepts/alpha.md
      - The filter and re-linearisation: concepts/filter.md
      - Latent MPC: concepts/mpc.md
  - Guides:
      - Your own system: guides/your-own-system.md
      - Plugins: guides/plugins.md
      - Foxglove: guides/foxglove.md
  - Results:
      - results/index.md
      - Prediction: results/prediction.md
      - Novelty: results/novelty.md
      - Balance: results/balance.md
      - Swing-up: results/swingup.md
      - UR10 control: results/ur10.md
      - Scene perturbations: results/scene-perturbations.md
  - Model cards:
      - models/index.md
      - pendulum: models/pendulum.md
      - pendulum_100k: models/pendulum_100k.md
      - pendulum_2nm: models/pendulum_2nm.md
      - ur10: models/ur10.md
  - Design rationale:
      - design/index.md
      - Control settings: design/control-settings.md
      - The demo's measurement noise: design/demo-noise.md
      - Re-linearisation: design/relinearization.md
      - Filter window and catch: design/swingup.md
      - The mirror view: design/mirror.md
      - Novelty thresholds: design/novelty.md
      - α as a share of the correction: design/alpha-share.md
      - Precision: design/precision.md
      - The fast training step: design/fast-training-step.md
      - ROS 2 bags: design/ros2-import.md
  - Reference:
      - Architecture: architecture.md
      - Python API:
          - api/index.md
          - lgssm_ppl.model: api/model.md
          - lgssm_ppl.kalman: api/kalman.md
          - lgssm_ppl.distributions: api/distributions.md
          - lgssm_ppl.dynamics: api/dynamics.md
          - lgssm_ppl.filtering: api/filtering.md
          - lgssm_ppl.novelty: api/novelty.md
          - lgssm_ppl.likelihoods: api/likelihoods.md
          - lgssm_ppl.checkpoint: api/checkpoint.md
          - lgssm_ppl.plugins: api/plugins.md
          - lgssm_ppl.mcap_log: api/mcap_log.md
          - lgssm_ppl.tasks.base: api/tasks.md
          - lgssm_ppl.control.config: api/control_config.md
          - lgssm_ppl.cards: api/cards.md
      - Command line: reference/cli.md
      - Conventions: reference/conventions.md
      - Benchmarks: reference/benchmarks.md
      - Reference settings: reference/reference-settings.md
      - UR10 dimensions: reference/ur10-dimensions.md
