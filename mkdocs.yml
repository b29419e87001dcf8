# The docs site: `make docs` builds it into site/ (not tracked); tests/test_docs.py builds it with --strict.
site_name: Bayesian rendezvous swarm
site_description: Bayesian rendezvous (Gowal & Martinoli, IROS 2011) for mixed real and simulated robot swarms on Eclipse Zenoh
docs_dir: docs
site_dir: site
strict: true
# generators and hooks live beside the pages; they are not pages
exclude_docs: |
  *.py
  __pycache__/
hooks:
  - docs/hooks.py
theme:
  name: material
  font: false  # no request to a font service: the site works offline, in a lab with no internet
  features:
    - navigation.sections
    - navigation.top
    - toc.follow
    - search.highlight
    - content.code.copy
plugins:
  - search
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  # docs/benchmarks.md includes bench/results.md, the tables swarm bench writes (a missing file fails the build)
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Reproducing the paper: paper.md
  - Simulated swarms: swarms.md
  - Running a lab: lab.md
  - ROS 2 robots and motion capture: ros2.md
  - Recording and analysis: recording.md
  - Deploying: deploy.md
  - Wire contract: wire.md
  - Extending: extending.md
  - Command line: cli.md
  - Benchmarks: benchmarks.md
  - The numerical core: core.md
