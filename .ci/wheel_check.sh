#!/usr/bin/env bash
# The project installed as a user of a release installs it: a wheel (not the editable checkout) in a
# clean virtual environment outside the checkout, then a smoke run from there that reads data only the
# wheel can bring (U from the medium-replay records in pipeline/experts/medium/). `make wheel-check`;
# `make test` runs it beside the suite. PY: the interpreter that builds the wheel (default .venv's).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=$(realpath -s "${PY:-.venv/bin/python}")
WORK=$(mktemp -d "${TMPDIR:-/tmp}/combou-wheel-check.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
start=$SECONDS
say() { echo "wheel check [$((SECONDS - start)) s]: $*"; }

# Built from a copy of the files git knows (tracked, or new and not ignored): a build/ folder left in
# the checkout by an earlier build could otherwise put modules deleted since into the wheel.
mkdir "$WORK/src"
git ls-files -z --cached --others --exclude-standard | tar --null --ignore-failed-read -T - -cf - 2>/dev/null \
    | tar -xf - -C "$WORK/src"
say "building the wheel (pip wheel --no-deps .) into $WORK/dist"
(cd "$WORK/src" && "$PY" -m pip wheel -q --no-deps . -w "$WORK/dist")
WHEEL=$(ls "$WORK"/dist/combou-*.whl)
say "built $(basename "$WHEEL")"

# Every data file the packages hold (anything tracked under them that is not Python) is in the wheel.
git ls-files combou_core pipeline flows | grep -v '\.py$' | "$PY" -c '
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
wanted = sys.stdin.read().split()
missing = [f for f in wanted if f not in names]
if missing:
    sys.exit("wheel check: missing from the wheel: " + " ".join(missing))
print(f"wheel check: the wheel holds all {len(wanted)} data files of the packages ({len(names)} files in all)")
' "$WHEEL"

say "installing it into a clean venv outside the checkout: $WORK/venv"
"$PY" -m venv "$WORK/venv"
VPY="$WORK/venv/bin/python"
# The CPU build of torch first, as `make install` does (a bare `torch` requirement would pull CUDA's).
env -u PYTHONPATH "$VPY" -m pip install -q torch==2.13.0
env -u PYTHONPATH "$VPY" -m pip install -q "$WHEEL"
mkdir "$WORK/run"
cd "$WORK/run"
where=$(env -u PYTHONPATH "$VPY" -c 'import flows, pipeline; print(pipeline.__file__)')
case "$where" in
  "$WORK/venv/"*) say "installed; pipeline imports from $where" ;;
  *) echo "wheel check: pipeline imports from $where, not from the clean venv" >&2; exit 1 ;;
esac

say "smoke run from $WORK/run: combou run --env hopper --variant v3 --profile smoke --set data.unlabeled_source=medium-replay"
env -u PYTHONPATH COMBOU_HOME="$WORK/home" OMP_NUM_THREADS=1 "$WORK/venv/bin/combou" run --env hopper --variant v3 \
    --seed 0 --profile smoke --set data.unlabeled_source=medium-replay --name wheel-check --quiet
say "the smoke run from the installed wheel finished"
