#!/usr/bin/env bash
# Density and bad pixels of our default SGM (crates/stereo), the default before issue 24, and
# OpenCV StereoSGBM (blockSize 5, P1 8*cn*25, P2 32*cn*25, uniqueness 10, speckle 100 / 2 px,
# disp12MaxDiff 1; MODE_SGBM and MODE_HH, grey and colour) on the same pixels: the simulator's
# noisiest tissue pairs (liver and chicken, tissue alone, sensor noise 2/5/8 grey levels, the
# loop's disparity range) and Middlebury Aloe at 640x480 (128 disparities, pixels both views see).
#
# OpenCV is only a benchmark reference: it goes into a throwaway virtualenv under /tmp and is
# never a dependency of any crate. SGM_VENV=/path reuses a venv with opencv-python-headless
# and numpy.
#
# Usage: bench/compare_sgm_density.sh [SEEDS] [NOISE]     (defaults 1,2,3 and 2,5,8)
set -euo pipefail

SEEDS="${1:-1,2,3}"
NOISE="${2:-2,5,8}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
WORK="$(mktemp -d /tmp/compare_sgm_density.XXXXXX)"
cleanup() { rm -rf "$WORK"; }
trap cleanup EXIT

# shellcheck source=bench/common.sh
source "$ROOT/bench/common.sh"
opencv_python "${SGM_VENV:-}" "$WORK"

echo "== building sgm_density and sgm_compare (release profile)" >&2
(cd "$ROOT" && nice -n 10 cargo build -q --release -p dissect-sim --example sgm_density \
  && nice -n 10 cargo build -q --release -p dissect-stereo --example sgm_compare)
SIM="$TARGET/release/examples/sgm_density"
ALOE="$TARGET/release/examples/sgm_compare"
PREVIOUS=(--no-smoothing --p1 10 --p2 120)

echo "== rendering and matching" >&2
"$SIM" --seeds "$SEEDS" --noise "$NOISE" --dump "$WORK/data" > /dev/null
"$SIM" --seeds "$SEEDS" --noise "$NOISE" --dump "$WORK/previous" "${PREVIOUS[@]}" > /dev/null
for d in "$WORK"/data/*/; do
  n="$(basename "$d")"
  mv "$d/ours.pfm" "$d/default.pfm"
  cp "$WORK/previous/$n/ours.pfm" "$d/previous.pfm"
done
"$ALOE" --size 640x480 --runs 1 --only 8 --dump "$WORK/data/aloe_640x480" > /dev/null
"$ALOE" --size 640x480 --runs 1 --only 8 --dump "$WORK/previous/aloe" "${PREVIOUS[@]}" > /dev/null
mv "$WORK/data/aloe_640x480/sgm8.pfm" "$WORK/data/aloe_640x480/default.pfm"
cp "$WORK/previous/aloe/sgm8.pfm" "$WORK/data/aloe_640x480/previous.pfm"

echo "== OpenCV on the same pixels" >&2
echo
echo "density: valid share of the pixels the truth sees in both views; bad1/bad2: share of the"
echo "valid pixels off by > 1 / > 2 px; bad2_all: valid and off by > 2 px, share of all truth pixels"
"$PY" "$ROOT/bench/sgbm_density.py" "$WORK"/data/*/
