# The documentation site: `mkdocs build --strict -f docs/mkdocs.yml -d DIR` (the `docs` extra).
# The pages are the Markdown files of docs/pages/ (mkdocs refuses a docs_dir that holds its
# own configuration file); the API reference is generated from the docstrings (numpydoc).
site_name: visiodometry
site_description: >-
  Dual ground-camera visiodometry fused with wheel odometry in GTSAM: trajectory smoothing,
  slip reports, joint kinematic-extrinsic calibration
docs_dir: pages
# Without -d the site goes to build/site/ (ignored by git), never among the sources.
site_dir: ../build/site
strict: true
theme:
  name: mkdocs
# Every link, anchor and page is checked: a warning fails the build (strict).
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
hooks:
  # lays the checkout out as the installed namespace for the API reference (see its docstring)
  - namespace.py
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # paths: set by namespace.py to a view of the checkout as the installed namespace
          options:
            docstring_style: numpy
            extensions:
              - sphinx_roles.py:SphinxRoles
            scoped_crossrefs: true
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
nav:
  - Home: index.md
  - Frames and sign conventions: conventions.md
  - The rig file: rig.md
  - Calibration: calibration.md
  - Recordings: recordings.md
  - The simulator: simulator.md
  - Shift estimation: shifts.md
  - The motion solve: motion.md
  - Fusion and slip reports: fusion.md
  - Running the commands: outputs.md
  - Tests and benchmarks: testing.md
  - Benchmark figures: benchmarks.md
  - API reference:
      - api/index.md
      - visiodometry.core: api/core.md
      - visiodometry.calibration: api/calibration.md
      - visiodometry.datasets: api/datasets.md
      - visiodometry.fusion: api/fusion.md
      - visiodometry.vision: api/vision.md
      - visiodometry.app: api/app.md
