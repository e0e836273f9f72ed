site_name: ltfed
site_description: Federated, temporal, vision-based autonomous driving with the Lightweight Temporal Transformer Decomposition
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
nav:
  - Home: index.md
  - The model: model.md
  - Data: data.md
  - Usage and configuration: usage.md
  - Federated learning: federated.md
  - Driving and deployment: driving.md
  - Distributed runs and security: distributed.md
  - Experiments and results: experiments.md
  - Benchmarks: benchmarks.md
  - Python API: api.md
  - Architecture: architecture.md
  - Reference:
      - Configuration: reference/config.md
      - Command line: reference/cli.md
exclude_docs: |
  generate.py
