# Example GitHub Actions workflow: check every cfabs spec on each push and pull request.
# Copy it to .github/workflows/cfabs-specs.yml in the repository that keeps your specs (here: under specs/).
# Failed conditions and spec errors appear as annotations on the spec lines (--format github); the JUnit
# report is uploaded as an artifact (and can feed a test-report action).
name: cfabs specs

on:
  push:
  pull_request:

jobs:
  check-specs:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"

      - name: Install cfabs
        # A release from your package index, or pin the cfabs repository: pip install "cfabs @ git+<URL>@<tag>"
        run: python -m pip install cfabs

      - name: Check every spec
        shell: bash
        run: |
          shopt -s globstar nullglob
          specs=(specs/**/*.yaml specs/**/*.yml)
          if [ ${#specs[@]} -eq 0 ]; then echo "::error::no spec found under specs/"; exit 2; fi
          # exit 0: every condition holds; 1: some condition fails or is inconclusive; 2: an invalid spec
          cfabs check --format github --junit reports/cfabs-junit.xml "${specs[@]}"

      - name: Upload the JUnit report
        if: always()  # also (above all) when the check failed
        uses: actions/upload-artifact@v4
        with:
          name: cfabs-junit
          path: reports/cfabs-junit.xml
          if-no-files-found: warn
