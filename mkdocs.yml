site_name: reachaudit
site_description: Reachability-based safety audits of robot flight logs
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
nav:
  - Home: index.md
  - User guide: guide.md
  - Concepts: concepts.md
  - Calibrated bounds: calibration.md
  - Commands:
      - audit and demo: reference/audit.md
      - export: reference/export.md
      - gap: reference/gap.md
      - compare: reference/compare.md
      - ingest: reference/ingest.md
      - identify: reference/identify.md
      - learn: reference/learn.md
      - kernel: reference/kernel.md
      - replay: reference/replay.md
      - paper: reference/paper.md
      - simulate: reference/simulate.md
  - Data:
      - Systems: systems.md
      - Log contract: logs.md
      - Effect vocabulary: effects.md
      - A log of your own: real-logs.md
  - Case studies:
      - PX4 hop: cases/px4-hop.md
      - CogniPilot Cub: cases/cognipilot-cub.md
      - ETH jay: cases/ethz-jay.md
      - JSK Hydra: cases/jsk-hydra.md
  - Batch processing: batch.md
  - Hostile input: hostile-input.md
  - Benchmarks: benchmarks.md
  - Development: development.md
exclude_docs: |
  gen_reference.py
  screenshots.py
