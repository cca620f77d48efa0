#!/usr/bin/env bash
# Install stereomamba into the current Python environment.
#   bash install.sh          runtime only
#   bash install.sh --dev    runtime + test tools (pytest, hypothesis, ruff, scikit-image) + ONNX extras
# A torch that is already installed (for example a CUDA build) is kept as it is, as long as it
# imports and is recent enough (>= 2.5). Where none is present we install a CPU build of
# $STEREOMAMBA_TORCH (default torch==2.13.0): a wheel pip finds locally (find-links) first,
# else the PyTorch CPU index, because PyPI's plain "torch" wheel for Linux is the multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")"
# the interpreter the README's "python -m pytest" runs, where there is one new enough
if [[ -z "${PYTHON:-}" ]] && command -v python >/dev/null 2>&1 \
    && python -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
  PYTHON=python
fi
PY=${PYTHON:-python3}
TORCH_SPEC=${STEREOMAMBA_TORCH:-torch==2.13.0}
CPU_INDEX=https://download.pytorch.org/whl/cpu

die() { printf 'install.sh: %b\n' "$*" >&2; exit 1; }

extras=""
for arg in "$@"; do
  case "$arg" in
    --dev) extras="[dev,onnx]" ;;
    -h|--help) sed -n '2,8p' "$(basename "$0")" | sed 's/^# \{0,1\}//'; exit 0 ;;  # cd'd to its folder above
    *) die "unknown argument '$arg' (usage: bash install.sh [--dev])" ;;
  esac
done

command -v "$PY" >/dev/null 2>&1 || die "no Python interpreter '$PY' (set PYTHON=/path/to/python3, version 3.10 or newer)"
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
  || die "stereomamba needs Python >= 3.10; $PY is $("$PY" -V 2>&1) (set PYTHON=/path/to/python3.10+)"
"$PY" -m pip --version >/dev/null 2>&1 || die "$PY has no pip; run '$PY -m ensurepip --upgrade' first"


# by its installed distribution, not by whether it imports: a broken CUDA build must not be replaced silently
installed=$("$PY" -c 'import importlib.metadata as m
try:
    print(m.version("torch"))
except m.PackageNotFoundError:
    pass')
if [[ -n "$installed" ]]; then
  if ! err=$("$PY" -c "import torch" 2>&1); then
    die "torch $installed is installed but does not import; fix or uninstall it, then rerun:\n$err"
  fi
  "$PY" -c 'import sys, torch
major, minor = (int(p) for p in torch.__version__.split("+")[0].split(".")[:2])
sys.exit((major, minor) < (2, 5))' \
    || die "torch $installed is older than 2.5, which stereomamba needs; upgrade it yourself (pip would replace it with PyPI's default build, on Linux the CUDA one)"
  echo "install.sh: keeping the installed torch $installed"
else
  echo "install.sh: no torch installed; installing a CPU build of $TORCH_SPEC"
  if "$PY" -m pip install --quiet --no-index --no-deps "$TORCH_SPEC" >/dev/null 2>&1; then
    "$PY" -m pip install --quiet "$TORCH_SPEC"  # the local wheel is in place; now its dependencies
  elif ! "$PY" -m pip install --quiet "$TORCH_SPEC" --index-url "$CPU_INDEX"; then
    # --index-url, not --extra-index-url: with PyPI beside it, an unreachable CPU index would
    # silently give PyPI's multi-GB CUDA build
    die "could not install a CPU build of $TORCH_SPEC (no local wheel, and $CPU_INDEX unreachable or without one for $("$PY" -V 2>&1)); install torch >= 2.5 yourself and rerun"
  fi
  if ! "$PY" -W ignore -c 'import sys, torch; sys.exit(torch.version.cuda is not None)'; then
    echo "install.sh: warning: the torch installed is a CUDA build ($("$PY" -W ignore -c 'import torch; print(torch.__version__)'))" >&2
  fi
  installed=$("$PY" -c 'import importlib.metadata as m; print(m.version("torch"))')
fi
# the torch found or installed above stays: pinned while the package and its extras resolve, so
# that pip fails loudly rather than swapping it (e.g. a pre-release 2.5 of an NGC container,
# which "torch>=2.5" alone would not count as 2.5)
constraint=$(mktemp)
trap 'rm -f "$constraint"' EXIT
printf 'torch==%s\n' "$installed" > "$constraint"
"$PY" -m pip install --quiet -e ".${extras}" -c "$constraint"
echo "install.sh: stereomamba installed ($("$PY" -c 'import stereomamba; print(stereomamba.__version__)'))"
