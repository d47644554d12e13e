site_name: dilu
site_description: LLM driving agents that reason with recalled experience and learn by reflection
repo_url: ""
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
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
nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Concepts: concepts.md
  - Write your own:
      - LLM client: interfaces/llm.md
      - Memory store: interfaces/memory.md
      - Descriptor: interfaces/descriptor.md
      - Environment, decoder, reflector: interfaces/others.md
  - Command line: cli.md
  - Evaluation protocol: protocol.md
  - API reference: api.md
