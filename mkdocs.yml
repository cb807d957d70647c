site_name: koopreach
site_description: Koopman-spectrum reachable sets for python-control nonlinear systems
docs_dir: docs
theme:
  name: readthedocs
nav:
  - Getting started: index.md
  - Paper reproduction: paper.md
  - Quarter-car model: quarter_car.md
  - Half-car model: half_car.md
  - Method: method.md
  - Guarantees: guarantees.md
  - Sensitivity: sensitivity.md
  - Examples:
      - "Quarter car, step by step": examples/quarter_car.ipynb
      - "Closed loop: skyhook damping": examples/closed_loop.ipynb
      - "Road bumps: output envelopes": examples/bump_envelope.ipynb
  - Road events: road_events.md
  - Your own set types: user_sets.md
  - Limitations and troubleshooting: limitations.md
  - Architecture: architecture.md
  - API reference: api.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
plugins:
  - search
  # The example notebooks (docs/examples/ links to examples/), executed at
  # every build: a notebook that fails fails the build (about a minute).
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: true
      allow_errors: false
      cache: false  # always the outputs of the code as it is
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
