#!/usr/bin/env bash
# Install stereomamba into the current Python environment.
#   bash install.sh          runtime only
#   bash install.sh --dev    runtime + test tools (pytest, hypothesis, ruff, scikit-image) + ONNX extras
# A torch that is already importable (for example a CUDA build) is kept as it is.
# Where none is present we install the CPU build named by $STEREOMAMBA_TORCH (default torch==2.13.0),
# because an unpinned "torch" would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
extras=""
if [[ "${1:-}" == "--dev" ]]; then extras="[dev,onnx]"; fi
if "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "install.sh: keeping the installed torch $("$PY" -c 'import torch; print(torch.__version__)')"
else
  echo "install.sh: no torch found; installing ${STEREOMAMBA_TORCH:-torch==2.13.0} (CPU build)"
  "$PY" -m pip install --quiet "${STEREOMAMBA_TORCH:-torch==2.13.0}"
fi
"$PY" -m pip install --quiet -e ".${extras}"
echo "install.sh: stereomamba installed ($("$PY" -c 'import stereomamba; print(stereomamba.__version__)'))"
