site_name: robq-sim
site_description: Robust quadratic output-feedback control under bounded, non-stochastic noise (Huang et al. 2022)
docs_dir: docs
site_dir: site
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
  - pymdownx.highlight
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Using it:
      - What a run writes: outputs.md
      - Verify: verify.md
      - Scenarios: scenarios.md
      - Scenario file reference: config.md
      - Python API: api.md
      - Gymnasium and dm_env: envs.md
      - Examples: examples.md
      - Rerun recordings: rerun.md
      - Recorders: recorders.md
      - Figures: figures.md
      - Safety and bad input: safety.md
  - Studies:
      - The arm: arm.md
      - Servo architectures: servo.md
      - Robots: robots.md
      - Decoupling: decoupling.md
      - Decoupling atlas: atlas.md
      - Baselines and campaigns: campaigns.md
      - Performance: performance.md
  - Reference:
      - The method: method.md
      - The design: DESIGN.md
      - The loop bank: loop-bank.md
      - The stacked environment step: stacked-step.md
      - The lean lane: lane.md
      - OFRMPC: ofrmpc.md
  - Reports:
      - Paper campaign: paper-campaign/report.md
      - Servo identification: servo-identification/report.md
      - Decoupling atlas: atlas-report/report.md
