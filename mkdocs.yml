site_name: koopreach
site_description: Koopman-spectrum reachable sets for python-control nonlinear systems
docs_dir: docs
theme:
  name: readthedocs
nav:
  - Getting started: index.md
  - Paper reproduction: paper.md
  - Quarter-car model: quarter_car.md
  - Method: method.md
  - Guarantees: guarantees.md
  - Sensitivity: sensitivity.md
  - API reference: api.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
plugins:
  - search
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
