# The documentation site: `pip install -c constraints.txt '.[docs]'`, then `mkdocs serve`
# (http://127.0.0.1:8000) or `mkdocs build --strict` (into site/). Builds offline.
site_name: foxhunt
site_description: Find radio emitters with UAVs - TDOA estimation and optimal path planning
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/reference.py
theme:
  name: material
  font: false  # the system's fonts: nothing fetched from the net when the pages are viewed
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - pymdownx.superfences
  - pymdownx.highlight
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - A study of your own scenario: tutorials/own-scenario.md
      - Locating a logged flight: tutorials/locate.md
      - Ingesting autopilot logs: tutorials/ingest.md
      - Flying against ArduPilot or PX4 SITL: tutorials/sitl.md
      - A sweep on a Dask cluster: tutorials/dask-sweep.md
  - Reference:
      - The scenario file: reference/scenario.md
      - Output files: reference/outputs.md
      - The command line: reference/cli.md
      - Studies at scale: reference/studies.md
      - "Flight data: locate and ingest": reference/flight-data.md
      - "Real-time guidance: plan and fly": reference/plan-and-fly.md
      - "The map: view and fly --map": map.md
      - Missions for QGroundControl: reference/missions.md
      - Geodetic positions and heights: reference/geodetic.md
      - The Python library: reference/library.md
      - API:
          - foxhunt: reference/api/foxhunt.md
          - foxhunt.models: reference/api/models.md
          - foxhunt.estimators: reference/api/estimators.md
          - foxhunt.planning: reference/api/planning.md
          - foxhunt.sim: reference/api/sim.md
          - foxhunt.outputs: reference/api/outputs.md
          - foxhunt.flight: reference/api/flight.md
          - foxhunt.signal: reference/api/signal.md
          - foxhunt.apps: reference/api/apps.md
  - Explanations:
      - What exactly is computed: explanations/maths.md
      - Measurement errors: explanations/measurement-errors.md
      - Estimators compared: estimators.md
      - Planners compared: planners.md
      - A moving emitter: moving.md
      - Realism studies: realism.md
      - "Signals: from IQ recordings to TOAs": signals.md
      - How fast: explanations/performance.md
      - Known limitations: explanations/limitations.md
      - Specification: SPEC.md
