#!/usr/bin/env bash
# Side-by-side chessboard detection, ours (crates/calibration find_chessboard) and OpenCV
# (findChessboardCorners + cornerSubPix), on exactly the same pixels in the same run: the 26
# real OpenCV sample views (640x480, 9x6) and dim, soft-focus, noisy synthetic 7x6 views
# (crates/calibration/tests/support/dim_board.rs) plus blank views that must yield nothing.
#
# OpenCV is only a benchmark reference: it goes into a throwaway virtualenv under /tmp and is
# never a dependency of any crate. CB_VENV=/path reuses a venv with opencv-python-headless.
#
# Rounds alternate ours / OpenCV so that load from other jobs on a shared machine hits both
# alike; per set we report the median over rounds of the mean per-view time (per view the
# fastest of RUNS runs).
#
# Usage: bench/compare_chessboard.sh [DIM_VIEWS] [RUNS] [ROUNDS]     (defaults 40, 3 and 3)
set -euo pipefail

DIM="${1:-40}"
RUNS="${2:-3}"
ROUNDS="${3:-3}"
# Threads on both sides (calib-targets computes the ChESS response with rayon; OpenCV has its
# own pool): one by default, for a per-view cost; CB_THREADS=N for N.
THREADS="${CB_THREADS:-1}"
export RAYON_NUM_THREADS="$THREADS"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK="$(mktemp -d /tmp/compare_chessboard.XXXXXX)"
cleanup() { rm -rf "$WORK"; }
trap cleanup EXIT

# shellcheck source=bench/common.sh
source "$ROOT/bench/common.sh"
opencv_python "${CB_VENV:-}" "$WORK"

echo "== building chessboard_bench (release profile)" >&2
(cd "$ROOT" && nice -n 10 cargo build -q --release -p dissect-calibration --example chessboard_bench)
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
OURS="$TARGET/release/examples/chessboard_bench"
"$OURS" --dim "$DIM" --runs 1 --dump "$WORK/views" > /dev/null

cat > "$WORK/opencv_cb.py" <<'PYEOF'
import json, sys, time
import cv2
import numpy as np

root, runs, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
cv2.setNumThreads(threads)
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
: > "$WORK/ours.txt"
: > "$WORK/opencv.txt"
for round in $(seq "$ROUNDS"); do
  echo "== round $round of $ROUNDS" >&2
  "$OURS" --dim "$DIM" --runs "$RUNS" | grep '^ours ' >> "$WORK/ours.txt"
  "$PY" "$WORK/opencv_cb.py" "$WORK/views" "$RUNS" "$THREADS" >> "$WORK/opencv.txt"
done

echo "OpenCV $("$PY" -c 'import cv2; print(cv2.__version__)'), $THREADS thread(s) each side, ours: find_chessboard defaults;"
echo "per view the fastest of $RUNS runs; median of $ROUNDS alternating rounds"
"$PY" - "$WORK/ours.txt" "$WORK/opencv.txt" <<'PYEOF'
import re, statistics, sys
def per_set(path, who):
    out, text = {}, {}
    for line in open(path):
        m = re.match(rf"{who} (\S+): (.*), ([0-9.]+) ms per view", line)
        if m:
            out.setdefault(m.group(1), []).append(float(m.group(3)))
            text[m.group(1)] = m.group(2)
    return {k: statistics.median(v) for k, v in out.items()}, text
(ours, ot), (cv, ct) = per_set(sys.argv[1], "ours"), per_set(sys.argv[2], "opencv")
print(f"{'set':<10} {'ours ms':>8} {'opencv ms':>10} {'ratio':>6}  ours | opencv")
for k in ours:
    if k in cv:
        print(f"{k:<10} {ours[k]:>8.2f} {cv[k]:>10.2f} {ours[k] / cv[k]:>6.2f}  {ot[k]} | {ct[k]}")
PYEOF
