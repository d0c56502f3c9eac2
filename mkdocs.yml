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
  - Mission data: mission.md
  - Sequences: sequence.md
  - ONNX: onnx.md
  - Configuration: configuration.md
  - Results: results.md
  - Baselines: baselines.md
  - API: api.md
  - Notes:
      - About the notes: notes/index.md
      - 2026-12-16 The first reference model ablations and dead ends: notes/2026-12-16-first-reference-ablations.md
      - 2026-12-17 Two and six cameras at once, and the pose term: notes/2026-12-17-more-cameras-and-pose-term.md
      - 2026-12-17 The shipped model's stages two to six: notes/2026-12-17-shipped-stages-2-to-6.md
      - 2026-12-18 A learned match refinement: notes/2026-12-18-match-refiner.md
      - 2026-12-18 A shallower matcher for speed: notes/2026-12-18-shallower-matcher.md
      - 2026-12-18 Training throughput of the reference recipe: notes/2026-12-18-training-throughput.md
      - 2026-12-23 A keypoint floor: notes/2026-12-23-keypoint-floor.md
      - 2026-12-23 How the pose pipeline's defaults were chosen: notes/2026-12-23-pose-choices.md
      - 2026-12-24 The experiment files before the 0.1 release: notes/2026-12-24-experiments-before-the-cut.md
      - 2026-12-24 Large turns, the light frame, and the shipped fine-tune: notes/2026-12-24-large-turns.md
      - 2026-12-24 The README's Results, honestly: notes/2026-12-24-readme-results.md
      - 2026-12-24 The results page before the 0.1 release: notes/2026-12-24-results-page.md
      - 2026-12-24 XFeat's LighterGlue as the matcher (coffee-fast.pt): notes/2026-12-24-xfeat-lighterglue.md
      - 2026-12-25 The 0.1 release, start-up and the pose covariance: notes/2026-12-25-release.md
      - 2026-12-25 Not determined, and a covariance with a floor: notes/2026-12-25-not-determined.md
      - 2026-12-25 Mission frames, lens distortion and SPICE: notes/2026-12-25-mission.md
      - 2026-12-25 Whole sequences, loop closures and the spin state: notes/2026-12-25-sequence.md
      - 2026-12-25 A low-rank matcher fitted to asteroid frames: notes/2026-12-25-low-rank-matcher.md
      - 2026-12-25 A rank-32 matcher fine-tuned with the shipped matcher as teacher: notes/2026-12-25-low-rank-distilled.md
      - 2026-12-25 Why a steady spin's pairs turn too little: notes/2026-12-25-pair-rotation-bias.md
      - 2026-12-25 ONNX Runtime, the pose stage, the speed-accuracy chart: notes/2026-12-25-onnx-and-the-pose-stage.md
      - 2026-12-25 int8 and bfloat16, and the rule's thin margin: notes/2026-12-25-int8-and-bfloat16.md
      - 2026-12-25 A covariance chosen by its likelihood, the pose graph, a loop on frame 0, two diagnoses: notes/2026-12-25-covariance-likelihood.md
