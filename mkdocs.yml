site_name: coffee
site_description: Shadow-aware keypoints, sparse descriptors and LightGlue matching for asteroid relative pose
repo_name: coffee
# Included into results.md by pymdownx.snippets, not a page of its own.
exclude_docs: |
  results/results.md
theme:
  name: material
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            docstring_style: google
            docstring_options:
              # Shapes, not types, are what these docstrings state; several params share one entry
              # ("image0, image1: ..."), which griffe renders as one row but cannot map to a name.
              warn_missing_types: false
              warn_unknown_params: false
            members_order: source
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: false
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Data: data.md
  - Training: training.md
  - Pose: pose.md
  - Configuration: configuration.md
  - Results: results.md
  - Baselines: baselines.md
  - API: api.md
