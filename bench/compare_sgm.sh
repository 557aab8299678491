#!/usr/bin/env bash
# Side-by-side speed and accuracy of our SGM (crates/stereo) and OpenCV StereoSGBM on
# Middlebury Aloe resized to 640x480 (128 disparities), in the same run on the same machine.
#
# OpenCV is only a benchmark reference: it is installed into a throwaway virtualenv under /tmp
# and is never a dependency of the crate. Set SGM_VENV=/path to reuse an existing venv that
# already has opencv-python-headless and numpy.
#
# Usage: bench/compare_sgm.sh [RUNS]      (default 9 runs per method; median reported)
set -euo pipefail

RUNS="${1:-9}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK="$(mktemp -d /tmp/compare_sgm.XXXXXX)"
cleanup() { rm -rf "$WORK"; }
trap cleanup EXIT

if [[ -n "${SGM_VENV:-}" ]]; then
  PY="$SGM_VENV/bin/python"
else
  echo "== creating throwaway virtualenv in $WORK/venv (opencv-python-headless, numpy)" >&2
  python3 -m venv "$WORK/venv"
  "$WORK/venv/bin/pip" install -q opencv-python-headless numpy >&2
  PY="$WORK/venv/bin/python"
fi

echo "== building sgm_compare (release profile)" >&2
(cd "$ROOT" && nice -n 10 cargo build -q --release -p dissect-stereo --example sgm_compare)

echo "== our SGM" >&2
"$ROOT/target/release/examples/sgm_compare" --size 640x480 --runs "$RUNS" --dump "$WORK/data" | tee "$WORK/ours.txt"

echo "== OpenCV StereoSGBM" >&2
"$PY" - "$WORK/data" "$RUNS" <<'PYEOF' | tee "$WORK/opencv.txt"
import sys, time
import numpy as np
import cv2

data, runs = sys.argv[1], int(sys.argv[2])

def read_pfm(path):
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        a = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4").reshape(h, w)
    return np.flipud(a)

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
    ch = 3 if colour else 1
    # SOURCES.md settings: blockSize 5, 128 disparities, P1 = 8*3*25, P2 = 32*3*25,
    # uniqueness 10, speckle 100/32 (P1/P2 use 3 channels as in the reference run).
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5,
                                 P1=8 * 3 * 25, P2=32 * 3 * 25, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=32, mode=mode)
    disp = sgbm.compute(left, right)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        disp = sgbm.compute(left, right)
        times.append((time.perf_counter() - t) * 1e3)
    ms = float(np.median(times))
    d = disp.astype(np.float32) / 16.0
    valid = disp >= 0  # invalid is (minDisparity - 1) * 16
    filled = known & valid
    bad_filled = filled & (np.abs(d - gt) > 2.0)
    n = known.sum()
    bad = (known & ~valid).sum() + bad_filled.sum()
    print(f"RESULT {name} ms_per_frame {ms:.1f} bad2_percent {100 * bad / n:.2f} "
          f"density_percent {100 * filled.sum() / n:.2f} "
          f"bad2_filled_percent {100 * bad_filled.sum() / max(filled.sum(), 1):.2f}")
PYEOF

echo
echo "== side by side (Aloe 640x480, 128 disparities, median of $RUNS runs, $(nproc) cores)"
awk '
  $1 == "RESULT" {
    for (i = 3; i < NF; i += 2) f[$i] = $(i + 1)
    ms[$2] = f["ms_per_frame"]; bad[$2] = f["bad2_percent"]; dens[$2] = f["density_percent"]; order[n++] = $2
  }
  END {
    printf "%-18s %10s %10s %10s %14s %14s\n", "method", "ms/frame", "bad2 %", "density %", "speed vs SGBM", "speed vs HH"
    for (i = 0; i < n; i++) {
      m = order[i]
      printf "%-18s %10.1f %10.2f %10.2f %13.2fx %13.2fx\n", m, ms[m], bad[m], dens[m], ms["opencv_sgbm"] / ms[m], ms["opencv_hh"] / ms[m]
    }
  }' "$WORK/ours.txt" "$WORK/opencv.txt"
echo "(speed vs X = X's ms / method's ms; above 1 means faster than X)"
