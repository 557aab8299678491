"""Density and bad pixels of OpenCV StereoSGBM and of our saved disparities on dumped pairs.

Run by bench/compare_sgm_density.sh. Usage: python sgbm_density.py DIR [DIR...]   (each DIR from `sgm_density --dump` or
`sgm_compare --dump`: left.png, right.png, left_rgb.png, right_rgb.png, gt.pfm, our *.pfm,
optional range.txt "min_disp num_disp"). A benchmark reference only, never a dependency.
"""
import os, sys
import numpy as np
import cv2

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pfm import read_pfm  # noqa: E402


def visible_in_both(gt):
    """Truth pixels the right view sees (as stereo::occlusion_mask): +inf elsewhere."""
    out = gt.copy()
    h, w = gt.shape
    for y in range(h):
        leftmost = np.inf
        row = gt[y]
        for x in range(w - 1, -1, -1):
            d = row[x]
            if not np.isfinite(d):
                continue
            xr = x - d
            if leftmost <= xr or xr < -0.5:
                out[y, x] = np.inf
            leftmost = min(leftmost, xr)
    return out


def measure(d, gt):
    known = np.isfinite(gt)
    valid = known & np.isfinite(d)
    err = np.abs(np.where(valid, d, 0) - np.where(known, gt, 0))
    n, v = known.sum(), valid.sum()
    b1 = (valid & (err > 1)).sum()
    b2 = (valid & (err > 2)).sum()
    return v / n, b1 / max(v, 1), b2 / max(v, 1), b2 / n


def sgbm(left, right, min_disp, num_disp, mode, cn):
    bs = 5
    m = cv2.StereoSGBM_create(minDisparity=min_disp, numDisparities=num_disp, blockSize=bs,
                              P1=8 * cn * bs * bs, P2=32 * cn * bs * bs, disp12MaxDiff=1,
                              uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                              mode=mode)
    raw = m.compute(left, right)
    d = raw.astype(np.float32) / 16.0
    d[raw < (min_disp) * 16] = np.inf  # invalid is (minDisparity - 1) * 16
    return d


print(f"{'pair':<16} {'method':<18} {'density':>8} {'bad1':>7} {'bad2':>7} {'bad2_all':>8}   (OpenCV {cv2.__version__})")
for data in sys.argv[1:]:
    name = os.path.basename(data.rstrip("/"))
    gt = read_pfm(f"{data}/gt.pfm")
    if not os.path.exists(f"{data}/range.txt"):
        # Middlebury: its truth covers occluded pixels too; keep the ones both views see.
        gt = visible_in_both(gt)
        min_disp, num_disp = 0, 128
    else:
        min_disp, num_disp = map(int, open(f"{data}/range.txt").read().split())
    rows = []
    for f in sorted(os.listdir(data)):
        if f.endswith(".pfm") and f != "gt.pfm":
            rows.append((f"ours_{f[:-4]}", read_pfm(f"{data}/{f}")))
    rows.sort(key=lambda r: r[0] != "ours_default")
    for label, mode in [("sgbm", cv2.STEREO_SGBM_MODE_SGBM), ("hh", cv2.STEREO_SGBM_MODE_HH)]:
        for suffix, flag, cn in [("gray", cv2.IMREAD_GRAYSCALE, 1), ("rgb", cv2.IMREAD_COLOR, 3)]:
            s = "" if suffix == "gray" else "_rgb"
            left = cv2.imread(f"{data}/left{s}.png", flag)
            right = cv2.imread(f"{data}/right{s}.png", flag)
            rows.append((f"opencv_{label}_{suffix}", sgbm(left, right, min_disp, num_disp, mode, cn)))
    for method, d in rows:
        dens, b1, b2, b2all = measure(d, gt)
        print(f"{name:<16} {method:<18} {dens:8.3f} {b1:7.4f} {b2:7.4f} {b2all:8.4f}")
