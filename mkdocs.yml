site_name: dilu
site_description: LLM driving agents that reason with recalled experience and learn by reflection
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
# The hook and its folder are build tooling, not pages.
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/cli_help.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            show_root_heading: true
            heading_level: 3
nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Concepts: concepts.md
  - Write your own:
      - LLM client: interfaces/llm.md
      - Memory store: interfaces/memory.md
      - Descriptor: interfaces/descriptor.md
      - Environment, decoder, reflector: interfaces/others.md
  - Guides:
      - Memory: memory.md
      - Learning: learning.md
      - Fast path and safety guard: fast-safe.md
      - The embedded LLM: embedded-llm.md
      - Memory from trajectories: trajectories.md
      - The teacher: teacher.md
      - The browser view: view.md
      - Distillation (System I): distill.md
  - Examples: examples.md
  - Command line: cli.md
  - Evaluation:
      - Protocol: protocol.md
      - Evaluating drivers: evaluation.md
      - Results: results.md
  - API reference: api.md
