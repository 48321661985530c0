#!/usr/bin/env bash
# Build the guide, the results log and the API reference (mkdocs + mkdocstrings) in strict mode: a
# broken link or reference fails. docs/index.md is the README with its links made relative to docs/.
set -euo pipefail
cd "$(dirname "$0")/.."
V="${VENV:-.venv}"
"$V/bin/python" - <<'PY'
from pathlib import Path
s = Path("README.md").read_text().replace("](docs/", "](")
Path("docs/index.md").write_text("<!-- generated from README.md by scripts/docs.sh; edit README.md -->\n" + s)
PY
NO_MKDOCS_2_WARNING=1 "$V/bin/mkdocs" build --strict --quiet "$@"
