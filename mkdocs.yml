site_name: edge-observer
site_description: Neural observers of PDE backstepping observers, served on edge hardware
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - scripts/docs_hooks.py
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Install and deploy: install.md
  - The daemon: daemon.md
  - Use it in your own loop: own-loop.md
  - Run-time assurance: assurance.md
  - Fleets and clusters: fleets.md
  - Model lifecycle: lifecycle.md
  - The closed loop: closed-loop.md
  - Parameter-varying plants: parameter-varying.md
  - Real sensors: sensors.md
  - Training and export: training.md
  - Adding a benchmark: plugins.md
  - Architecture: architecture.md
  - Speed: speed.md
  - Results: results.md
  - Changelog: changelog.md
