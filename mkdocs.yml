site_name: mvdepth
site_description: Multi-view depth estimation with camera-aware attention
docs_dir: docs
strict: true
validation:  # every link and anchor must resolve (strict turns these into errors)
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - toc: {permalink: true}
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets: {base_path: ["."], check_paths: true}
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - Guide:
      - The PE library: pe.md
      - The depth model: model.md
      - Data: data.md
      - Training: training.md
      - Evaluation and prediction: evaluation-and-prediction.md
      - The viewer: viewer.md
      - Conventions: conventions.md
      - Failure behaviour: failure-behaviour.md
      - Layout: layout.md
  - Studies:
      - The PE study: study.md
      - "Study protocol (pre-registered)": study-protocol.md
      - "The identifiability probe": probe.md
      - Small CPU study: study-small-cpu.md
      - "Small CPU study: history": study-small-cpu-history.md
      - Ray-space study: study-ray-space.md
      - Paper fidelity: paper-fidelity.md
  - Benchmarks: benchmarks.md
  - API:
      - mvdepth.pe: api/pe.md
      - mvdepth.geometry: api/geometry.md
      - mvdepth.model: api/model.md
      - mvdepth.data: api/data.md
      - Training and runs: api/train.md
      - Evaluation: api/eval.md
      - Prediction and export: api/export.md
