# The taco-bench docs site: `nox -s docs` builds it (`mkdocs build --strict`) and checks it
# in headless Chromium (docs/check_site.py).
#
# Why MkDocs with Material rather than Sphinx with furo: every page here is Markdown
# already (README, SUBMITTING.md, docs/*.md, and the pages generated from the cards), and
# MkDocs takes it as it is where Sphinx would want MyST for each; a mkdocs hook
# (docs/gen_pages.py) writes the card pages and the navigation before every build, so
# `mkdocs build` and `mkdocs serve` need no step of their own; Material brings a
# client-side search that works from a static folder; and mkdocstrings reads the
# docstrings statically (griffe), without importing torch or Meta-World.
site_name: taco-bench
site_description: Multi-task and transfer RL on Meta-World v3, the TaCo paper's protocols, reference methods and leaderboard.
docs_dir: docs/site          # index.md and api/ are committed; the hook writes the rest
site_dir: build/site
strict: true
hooks:
  - docs/gen_pages.py        # generated pages and the navigation (on_config)

theme:
  name: material
  font: false                # system fonts: the site loads nothing from the network
  features:
    - navigation.sections
    - navigation.top
    - search.suggest
    - search.highlight
    - content.code.copy

plugins:
  # Material's recommended separator: words split at punctuation too. With whitespace and
  # hyphens only, citations such as paco_mtsac.py:980 became whole words, and lunr's
  # prefix search for "PaCo" then failed in the browser ("reading '_index'": its token
  # set held a word its index did not), so the search box found nothing.
  - search:
      separator: '[\s\-,:!=\[\]()"`/]+|\.(?!\d)|&[lg]t;|(?!\b)(?=[A-Z][a-z])'
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_symbol_type_heading: true
            members_order: source
            separate_signature: true
            show_signature_annotations: true
            merge_init_into_class: true
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
