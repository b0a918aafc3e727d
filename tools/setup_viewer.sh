#!/usr/bin/env bash
# make setup-viewer: the optional rerun web viewer (`./omni view --rerun`) on top of .venv.
# requirements/rerun.lock pins only what jazzy.lock does not, so it installs with --no-deps and
# cannot move a version the project runs on. About 700 MB; `make setup` and `make test` never
# install it. A new jazzy.lock rebuilds .venv without it: run this again then.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
LOCK="$ROOT/requirements/rerun.lock"
STAMP="$VENV/.omni-rerun"
cd "$ROOT"

say() { printf 'setup-viewer: %s\n' "$*"; }
die() { printf 'setup-viewer: error: %s\n' "$*" >&2; exit 1; }

[ -x "$VENV/bin/python" ] || die ".venv is missing; run 'make setup' first"
want="$(sha256sum "$LOCK" | cut -c1-16)"
if [ "$(cat "$STAMP" 2>/dev/null)" = "$want" ]; then
  say "rerun viewer is up to date"
  exit 0
fi
say "installing the rerun viewer from ${LOCK#"$ROOT"/} (about 700 MB)"
mkdir -p "$ROOT/log"
if ! "$VENV/bin/pip" install --disable-pip-version-check --require-hashes --no-deps -r "$LOCK" \
      > "$ROOT/log/omni-pip-viewer.txt" 2>&1; then
  grep -v '^WARNING: Location' "$ROOT/log/omni-pip-viewer.txt" | tail -n 20 >&2
  die "pip could not install ${LOCK#"$ROOT"/}; the full output is in log/omni-pip-viewer.txt"
fi
"$VENV/bin/pip" check --disable-pip-version-check >> "$ROOT/log/omni-pip-viewer.txt" 2>&1 \
  || die "pip check failed after installing the viewer; see log/omni-pip-viewer.txt"
echo "$want" > "$STAMP"
say "ready: ./omni view --rerun"
