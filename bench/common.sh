# Shared by the bench/compare_*.sh scripts (sourced, not run).
#
# opencv_python VENV WORK: sets PY to a Python with opencv-python-headless and numpy: VENV's
# when given (a venv that already has them), else a throwaway one created in WORK/venv.
# OpenCV is a benchmark reference only, never a dependency of any crate.
opencv_python() {
  local venv="$1" work="$2"
  if [[ -n "$venv" ]]; then
    PY="$venv/bin/python"
  else
    echo "== creating throwaway virtualenv in $work/venv (opencv-python-headless, numpy)" >&2
    python3 -m venv "$work/venv"
    "$work/venv/bin/pip" install -q opencv-python-headless numpy >&2
    PY="$work/venv/bin/python"
  fi
}
