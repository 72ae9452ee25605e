site_name: LAC — Light Actor, deep Critic
site_description: Offline RL with a deep categorical critic and a tiny deployable actor
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            show_source: false
            docstring_style: google
            show_root_heading: true
            members_order: source
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
nav:
  - Home: index.md
  - Guides:
      - Quick start: guide/quickstart.md
      - Data and your own data: guide/data.md
      - Users' own data in depth: own_data.md
      - Training and presets: guide/training.md
      - Fine-tuning online: guide/finetuning.md
      - Actor families and baselines: families.md
      - Export and deployment: guide/deployment.md
      - The C actor on the edge: edge.md
      - Latency: guide/latency.md
      - Sweeps and Ray: guide/sweeps.md
      - Reproducing the paper's tables: guide/reproducing.md
      - Layout: guide/layout.md
  - Results:
      - Experiments: experiments/index.md
      - Table 5 on scene: experiments/scene-table5-20k.md
      - The scaling figures on scene: experiments/scene-scaling-20k.md
      - Table 3 on scene: experiments/scene-table3-20k.md
      - A Table-2 row on scene: experiments/scene-table2-20k.md
      - Offline-to-online on scene: experiments/scene-finetune-20k.md
      - Table 5, faithful baselines: experiments/table5-faithful-20k.md
      - Table 3 at 100K: experiments/table3-100k.md
      - LAC vs TD3+BC at 100K: experiments/lac-vs-td3bc-100k.md
      - Table 5 against stand-ins: experiments/table5-20k-stand-ins.md
      - Settling the defaults: experiments/defaults-20k.md
      - Experiment log: experiments/log.md
      - Benchmarks: benchmarks.md
  - CLI: cli.md
  - API reference:
      - lac.load and the runtime: api/runtime.md
      - Configuration: api/config.md
      - The algorithm: api/algo.md
      - Data: api/data.md
      - Training runs and sweeps: api/run.md
      - Export: api/export.md
