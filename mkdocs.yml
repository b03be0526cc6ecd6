site_name: diffpose
repo_name: diffpose
theme:
  name: material
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            # the house docstrings give shapes and units in prose, not types (those are in the
            # signatures), a Returns section is a paragraph, not a list of named values, and
            # related parameters are documented together ("max_steps, rtol, atol: ..."), which
            # griffe's Google parser reads as one unknown parameter name
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
              returns_multiple_items: false
# under --strict these fail the build too: a page left out of the nav, links to pages or
# anchors that do not exist, absolute links
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - pymdownx.arithmatex:
      generic: true
  - admonition
  - tables
nav:
  - Getting started: index.md
  - The diffpose command (track, solve, batch, run.json): cli.md
  - Conventions: conventions.md
  - Architecture: architecture.md
  - Core engine: core.md
  - Calibration: calibration.md
  - Multi-view calibration and distortion: multiview.md
  - Joint refinement: joint_refinement.md
  - Image I/O: io.md
  - Trials in and out (XMALab, DeepLabCut, Autoscoper, video): interop.md
  - Simulation: simulation.md
  - Detection and tracking: tracking.md
  - Finding bodies without clicks: find_bodies.md
  - Smoothed tracking: smoothing.md
  - Uncertainty and posteriors: uncertainty.md
  - Validation against a reference (compare): compare.md
  - Design and error budgets: design.md
  - Benchmarks: benchmarks.md
  - Smoothing results: smoothing_results.md
  - API reference: api.md
