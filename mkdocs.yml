# The documentation site: `pip install mkdocs && mkdocs serve` (or `mkdocs build`).
# docs/scenario.md is generated: python -m rdv_sumo.cli.reference > docs/scenario.md
site_name: rdv-sumo
docs_dir: docs
nav:
  - Home: index.md
  - One mission: missions.md
  - Your own network and demand: demand.md
  - The method: method.md
  - Risk and calibration: risk-and-calibration.md
  - Route changes: route-changes.md
  - Fleets: fleets.md
  - Batches and profiles: batch.md
  - Network-wide history: history.md
  - Scenario reference: scenario.md
  - Python API: python.md
  - Results: results.md
  - Benchmarks: benchmarks.md
