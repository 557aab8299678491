#!/usr/bin/env bash
# Side-by-side chessboard detection, ours (crates/calibration find_chessboard) and OpenCV
# (findChessboardCorners + cornerSubPix), on exactly the same pixels in the same run: the 26
# real OpenCV sample views (640x480, 9x6) and dim, soft-focus, noisy synthetic 7x6 views
# (crates/calibration/tests/support/dim_board.rs) plus blank views that must yield nothing.
#
# OpenCV is only a benchmark reference: it goes into a throwaway virtualenv under /tmp and is
# never a dependency of any crate. CB_VENV=/path reuses a venv with opencv-python-headless.
#
# Usage: bench/compare_chessboard.sh [DIM_VIEWS] [RUNS]     (defaults 40 and 3; per view the
#        fastest of RUNS runs is kept, for both sides)
set -euo pipefail

DIM="${1:-40}"
RUNS="${2:-3}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK="$(mktemp -d /tmp/compare_chessboard.XXXXXX)"
cleanup() { rm -rf "$WORK"; }
trap cleanup EXIT

if [[ -n "${CB_VENV:-}" ]]; then
  PY="$CB_VENV/bin/python"
else
  echo "== creating throwaway virtualenv in $WORK/venv (opencv-python-headless, numpy)" >&2
  python3 -m venv "$WORK/venv"
  "$WORK/venv/bin/pip" install -q opencv-python-headless numpy >&2
  PY="$WORK/venv/bin/python"
fi

echo "== building chessboard_bench (release profile)" >&2
(cd "$ROOT" && nice -n 10 cargo build -q --release -p dissect-calibration --example chessboard_bench)
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
"$TARGET/release/examples/chessboard_bench" --dim "$DIM" --runs "$RUNS" --dump "$WORK/views" > "$WORK/ours.txt"

cat > "$WORK/opencv_cb.py" <<'PYEOF'
import json, sys, time
import cv2
import numpy as np

root, runs = sys.argv[1], int(sys.argv[2])
cv2.setNumThreads(1)
views = json.load(open(f"{root}/views.json"))
crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
sets = {}
for v in views:
    img = cv2.imread(f"{root}/{v['file']}", cv2.IMREAD_GRAYSCALE)
    size = (v["cols"], v["rows"])
    best, ok, pts = float("inf"), False, None
    for _ in range(runs):
        t = time.perf_counter()
        ok, c = cv2.findChessboardCorners(img, size, flags)
        if ok:
            c = cv2.cornerSubPix(img, c, (5, 5), (-1, -1), crit)
        best = min(best, (time.perf_counter() - t) * 1e3)
        pts = c
    rms = None
    if ok and v["truth"] is not None:
        p = pts.reshape(v["rows"], v["cols"], 2)
        t = np.array(v["truth"]).reshape(v["rows"], v["cols"], 2)
        # OpenCV may start at any end of the board: the best of its four orderings.
        cands = [p, p[::-1, ::-1], p[::-1, :], p[:, ::-1]]
        rms = min(float(np.sqrt(((q - t) ** 2).sum(-1).mean())) for q in cands)
    s = sets.setdefault(v["set"], [0, 0, 0.0, []])
    s[0] += 1; s[1] += int(ok); s[2] += best
    if rms is not None:
        s[3].append(rms)
for name, (n, found, ms, rms) in sets.items():
    within = sum(r < 0.3 for r in rms)
    mean = sum(rms) / len(rms) if rms else float("nan")
    print(f"opencv {name}: found {found} of {n}, {within} within 0.3 px rms (mean rms {mean:.3f} px), {ms / n:.2f} ms per view")
PYEOF
"$PY" "$WORK/opencv_cb.py" "$WORK/views" "$RUNS" > "$WORK/opencv.txt"

echo "OpenCV $("$PY" -c 'import cv2; print(cv2.__version__)') (1 thread), ours: find_chessboard defaults; fastest of $RUNS runs per view"
grep '^ours ' "$WORK/ours.txt"
cat "$WORK/opencv.txt"
"$PY" - "$WORK/ours.txt" "$WORK/opencv.txt" <<'PYEOF'
import re, sys
def per_set(path, who):
    out = {}
    for line in open(path):
        m = re.match(rf"{who} (\S+): .* ([0-9.]+) ms per view", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out
ours, cv = per_set(sys.argv[1], "ours"), per_set(sys.argv[2], "opencv")
for k in ours:
    if k in cv:
        print(f"time ratio ours/opencv {k}: {ours[k] / cv[k]:.2f}")
PYEOF
