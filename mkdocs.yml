# The documentation site: `make docs` (mkdocs build --strict into site/). Every ```bash and ```python block of
# docs/*.md is executed by tests/test_docs_commands.py; schema/SCHEMA.md and schema/SERVING.md stay the spec and
# are included, not copied (pymdownx.snippets).
site_name: SmartPretrain
site_description: Convert motion-forecasting datasets into one shard format, share and stream them, and pre-train
  trajectory backbones with SmartPretrain.
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _hooks/
hooks:
  - docs/_hooks/api_source.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [build/docs-api]  # made by docs/_hooks/api_source.py: smartpretrain/{schema,convert,train}
          options:
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            docstring_style: google
            merge_init_into_class: true

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [!relative $config_dir]
      check_paths: true

nav:
  - Home: index.md
  - Install: install.md
  - Convert datasets:
      - convert/index.md
      - Argoverse 2: convert/argoverse2.md
      - Argoverse 1: convert/argoverse1.md
      - Waymo Open Motion: convert/waymo.md
      - Lyft Level 5: convert/lyft.md
      - INTERACTION: convert/interaction.md
      - Generated data: convert/generator.md
      - Scale out on a cluster: convert/scale-out.md
  - Share shards:
      - Inspect, validate, manage: shards.md
      - Serve and mirror: share.md
      - Serving in production: serving.md
  - Stream into your training: streaming.md
  - Train:
      - Pre-train: pretrain.md
      - Fine-tune, evaluate, predict: finetune.md
      - Backbones: backbones.md
      - Reproduce a paper table: reproduce.md
      - Train on a cluster: cluster.md
  - Extend:
      - Add a dataset: extend/dataset.md
      - Add a backbone: extend/backbone.md
      - Add an objective: extend/objective.md
  - Reference:
      - Shard format: format.md
      - Reliability: reliability.md
      - Figures: figures.md
      - API: api.md
      - Project layout: layout.md
