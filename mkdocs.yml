site_name: acch-servo
site_description: Distributed reinforcement learning of appearance-based visual servoing over Zenoh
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
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The method:
      - The ACCH: acch.md
      - The simulated world: world.md
      - The codebook metric: codebook.md
      - The goal check's calibration: calibration.md
  - The system:
      - Actors, learner and messages: system.md
      - Scaling: scaling.md
      - Deployment (compose, several hosts): deployment.md
      - Reliability: reliability.md
      - Security: security.md
      - Monitoring and evaluation: monitoring.md
  - Results:
      - The grasp pose to a degree: precise.md
      - The default, every time: default.md
      - Reproducing the paper: reproduction.md
      - Few trials: few-trials.md
      - Illumination: illumination.md
      - A real camera: real-camera.md
      - Any textured object: objects.md
  - On a real arm: real-arm.md
  - Reference:
      - Python API: api.md
      - Dependencies: dependencies.md
