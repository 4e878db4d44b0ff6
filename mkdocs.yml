site_name: dbb_gym
site_description: Multirobot transport of a large deformable sheet, as Gymnasium and PettingZoo environments with a certified CBF-QP shield.
repo_name: dbb-gym/dbb_gym
repo_url: https://github.com/dbb-gym/dbb_gym
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _griffe/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The environments: environments.md
  - The shield:
      - The shield and its guarantee: shield.md
      - What leaked and what was fixed: safety.md
  - Learning and evaluation: learning.md
  - The paper's reproduction: reproduction.md
  - Beyond the paper: beyond.md
  - Scaling out with Ray: ray.md
  - Speed: speed.md
  - Design: design.md
  - API reference:
      - reference/index.md
      - Environments and shields: reference/envs.md
      - Engine: reference/engine.md
      - CBF-QP: reference/cbf.md
      - Model and identification: reference/model.md
      - Simulator: reference/sim.md
      - Control: reference/control.md
      - Policies and scenarios: reference/policies.md
      - Training, evaluation, Ray: reference/training.md
      - Studies and tools: reference/analysis.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.inlinehilite

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            extensions:
              - griffe_sphinx
              - docs/_griffe/sphinx_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_[^_]", "!^__(?!call__)"]
            heading_level: 2
