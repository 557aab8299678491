#!/usr/bin/env bash
# Side-by-side speed and accuracy of our SGM (crates/stereo) and OpenCV StereoSGBM on
# Middlebury Aloe resized to 640x480 (128 disparities), in the same run on the same machine.
#
# OpenCV is only a benchmark reference: it is installed into a throwaway virtualenv under /tmp
# and is never a dependency of the crate. Set SGM_VENV=/path to reuse an existing venv that
# already has opencv-python-headless and numpy.
#
# Both sides get exactly the same pixels: our example writes the resized views and ground
# truth, OpenCV reads them. Rounds alternate ours / OpenCV so that load from other jobs on a
# shared machine hits both alike; per method we report the median over rounds of the per-round
# median time, and the fastest single frame seen.
#
# Usage: bench/compare_sgm.sh [RUNS_PER_ROUND] [ROUNDS]     (defaults 5 and 3)
set -euo pipefail

RUNS="${1:-5}"
ROUNDS="${2:-3}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK="$(mktemp -d /tmp/compare_sgm.XXXXXX)"
cleanup() { rm -rf "$WORK"; }
trap cleanup EXIT

# shellcheck source=bench/common.sh
source "$ROOT/bench/common.sh"
opencv_python "${SGM_VENV:-}" "$WORK"

echo "== building sgm_compare (release profile)" >&2
(cd "$ROOT" && nice -n 10 cargo build -q --release -p dissect-stereo --example sgm_compare)
OURS="${CARGO_TARGET_DIR:-$ROOT/target}/release/examples/sgm_compare"
"$OURS" --size 640x480 --runs 1 --dump "$WORK/data" > /dev/null

cat > "$WORK/opencv_sgbm.py" <<'PYEOF'
import sys, time
import numpy as np
import cv2

data, runs = sys.argv[1], int(sys.argv[2])

sys.path.insert(0, sys.argv[3])
from pfm import read_pfm  # noqa: E402

gt = read_pfm(f"{data}/gt.pfm")
known = np.isfinite(gt)
print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}")
for name, mode, colour in [
    ("opencv_sgbm", cv2.STEREO_SGBM_MODE_SGBM, True),
    ("opencv_hh", cv2.STEREO_SGBM_MODE_HH, True),
    ("opencv_sgbm_3way", cv2.STEREO_SGBM_MODE_SGBM_3WAY, True),
    ("opencv_sgbm_gray", cv2.STEREO_SGBM_MODE_SGBM, False),
]:
    suffix = "_rgb" if colour else ""
    flag = cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE
    left = cv2.imread(f"{data}/left{suffix}.png", flag)
    right = cv2.imread(f"{data}/right{suffix}.png", flag)
    # SOURCES.md settings: blockSize 5, 128 disparities, P1 = 8*3*25, P2 = 32*3*25,
    # uniqueness 10, speckle 100/32 (P1/P2 for 3 channels, as in the reference run).
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5,
                                 P1=8 * 3 * 25, P2=32 * 3 * 25, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=32, mode=mode)
    disp = sgbm.compute(left, right)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        disp = sgbm.compute(left, right)
        times.append((time.perf_counter() - t) * 1e3)
    d = disp.astype(np.float32) / 16.0
    valid = disp >= 0  # invalid is (minDisparity - 1) * 16
    filled = known & valid
    bad_filled = filled & (np.abs(d - gt) > 2.0)
    n = known.sum()
    bad = (known & ~valid).sum() + bad_filled.sum()
    print(f"RESULT {name} ms_per_frame {np.median(times):.1f} min_ms {min(times):.1f} "
          f"bad2_percent {100 * bad / n:.2f} density_percent {100 * filled.sum() / n:.2f} "
          f"bad2_filled_percent {100 * bad_filled.sum() / max(filled.sum(), 1):.2f}")
PYEOF

for round in $(seq "$ROUNDS"); do
  echo "== round $round/$ROUNDS: our SGM" >&2
  "$OURS" --size 640x480 --runs "$RUNS" --fill-too | tee -a "$WORK/results.txt"
  echo "== round $round/$ROUNDS: OpenCV StereoSGBM" >&2
  "$PY" "$WORK/opencv_sgbm.py" "$WORK/data" "$RUNS" "$ROOT/bench" | tee -a "$WORK/results.txt"
done

echo
echo "== side by side: Aloe 640x480, 128 disparities, $ROUNDS rounds x $RUNS frames, $(nproc) cores, $(uptime | sed 's/.*load/load/')"
awk '
  $1 == "RESULT" {
    delete f
    for (i = 3; i < NF; i += 2) f[$i] = $(i + 1)
    m = $2
    if (!(m in seen)) { seen[m] = 1; order[n++] = m; best[m] = f["min_ms"] }
    k = cnt[m]++; med[m, k] = f["ms_per_frame"]
    if (f["min_ms"] < best[m]) best[m] = f["min_ms"]
    bad[m] = f["bad2_percent"]; dens[m] = f["density_percent"]
  }
  function median(m,    i, j, t, c, a) {
    c = cnt[m]
    for (i = 0; i < c; i++) a[i] = med[m, i]
    for (i = 1; i < c; i++) { t = a[i]; for (j = i - 1; j >= 0 && a[j] > t; j--) a[j + 1] = a[j]; a[j + 1] = t }
    return (c % 2) ? a[int(c / 2)] : (a[c / 2 - 1] + a[c / 2]) / 2
  }
  END {
    for (i = 0; i < n; i++) ms[order[i]] = median(order[i])
    printf "%-18s %9s %9s %8s %10s %9s %9s\n", "method", "ms/frame", "fastest", "bad2 %", "density %", "vs SGBM", "vs HH"
    for (i = 0; i < n; i++) {
      m = order[i]
      printf "%-18s %9.1f %9.1f %8.2f %10.2f %8.2fx %8.2fx\n", m, ms[m], best[m], bad[m], dens[m], ms["opencv_sgbm"] / ms[m], ms["opencv_hh"] / ms[m]
    }
  }' "$WORK/results.txt"
echo "(ms/frame: median over rounds of each round's median; vs X = X's ms / method's ms, above 1 = faster than X;"
echo " bad2 %: ground-truth pixels missing or off by > 2 px; *_fill: ours with background fill of invalid pixels)"
