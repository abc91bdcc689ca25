# pre-commit hook definitions for repositories that keep cfabs specs (https://pre-commit.com).
# In your .pre-commit-config.yaml:
#   - repo: <this repository's URL>
#     rev: <a tag or commit>
#     hooks:
#       - id: cfabs-check
#         files: ^specs/.*\.ya?ml$   # optional: only the specs under specs/
- id: cfabs-check
  name: cfabs check
  description: Validate cfabs network specs and verify every condition (exit 1 fails, 2 invalid spec).
  entry: cfabs check
  language: python
  files: \.ya?ml$
  # YAML files that are never specs: pre-commit's own configuration and GitHub workflows
  exclude: (^|/)\.pre-commit-(config|hooks)\.ya?ml$|^\.github/
  require_serial: false
