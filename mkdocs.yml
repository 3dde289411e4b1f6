# The user's documents: `./run docs` (or `mkdocs build --strict`) builds them into site/.
site_name: cmmvision
site_description: "Keep coordinate measuring machines from crashing: camera-to-CMM calibration, collision checks, an I++ DME guard."
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    primary: blue grey
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
nav:
  - Home: index.md
  - Install: install.md
  - Workflows:
      - The demo: demo.md
      - Simulate sessions and images: simulate.md
      - Calibrate a camera: calibration.md
      - Check a camera: check.md
      - Check a program's path: check-path.md
      - The virtual CMM (serve): serve.md
      - The guard in front of a CMM: guard.md
      - Track the workspace: track.md
      - Monitor a running machine: monitor.md
      - Recordings and replay: recordings.md
  - File formats:
      - Conventions: formats/index.md
      - camera.yaml: formats/camera.md
      - Calibration session: formats/session.md
      - calibration.json: formats/calibration.md
      - Check files and reports: formats/check.md
      - scene.toml: formats/scene.md
      - Machine and probe files: formats/models.md
      - Motion programs: formats/programs.md
      - check-path report: formats/check-path-report.md
      - track report: formats/track-report.md
      - Position logs: formats/positions.md
      - Guard decision log: formats/guard-log.md
      - Simulator files: formats/simulator.md
  - Reference:
      - Command line: cli.md
      - Python API: python-api.md
      - I++ DME support: ippdme.md
  - Benchmarks: benchmarks.md
  - Development: development.md
