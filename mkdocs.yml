site_name: keyservo
site_description: Markerless, calibration-free visual servoing of a robot arm from one fixed camera, over Zenoh.
repo_name: keyservo
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _hooks/
  headline.toml
  *.png.license

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    scheme: default
    primary: blue grey

hooks:
  - docs/_hooks/site.py

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            show_symbol_type_heading: true
            members_order: source
            docstring_style: sphinx
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Command line: cli.md
  - Concepts:
      - Architecture: architecture.md
      - Wire protocol: protocol.md
      - Rig files: rig-files.md
      - Your own arm: your-own-arm.md
      - Servo and tracker: servo-and-tracker.md
  - Guides:
      - Running across machines: across-machines.md
      - Secure mode: secure.md
      - Real hardware: hardware.md
      - A Franka through franky: hardware-franka.md
      - ROS 2 bags: ros2.md
      - Scenes and datasets: scenes-datasets.md
      - Training and models: training-models.md
      - Occlusion: occlusion.md
      - Performance: performance.md
  - API reference:
      - Messages: reference/messages.md
      - Rig profiles: reference/rig.md
      - Driver layer: reference/driver.md
  - Changelog: changelog.md
