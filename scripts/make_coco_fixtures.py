#!/usr/bin/env python3
"""Build the COCO fixtures of dissect-perception and their expected numbers with pycocotools.

The Rust crate must reproduce pycocotools' COCOeval to 1e-4 on every statistic; this script
makes the evidence. It writes, under crates/perception/tests/data/coco/:

  polygons.json          polygons and the RLE pycocotools rasterises them to (frPoly)
  <fixture>/gt.json      a ground-truth dataset
  <fixture>/dt_*.json    result files
  expected.json          for every (fixture, result file, iou type): the 12 (or 10) summary
                         statistics and per-category AP (IoU .50:.95, area all, last maxDets)

Everything is seeded, so running it again gives the same files. pycocotools is only needed
here, never by the crate or its tests:

  python3 -m venv /tmp/cocovenv && /tmp/cocovenv/bin/pip install pycocotools numpy
  /tmp/cocovenv/bin/python scripts/make_coco_fixtures.py

With --bench DIR it instead times pycocotools on DIR/gt.json with DIR/dt.json (as written by
`cargo run --release -p dissect-perception --example coco_eval_bench -- --write DIR`).
"""

import argparse
import contextlib
import copy
import importlib.metadata
import io
import json
import os
import sys
import time

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "crates", "perception",
                   "tests", "data", "coco")

TISSUES = ["chicken_meat", "chicken_skin", "pig_liver", "pig_gallbladder"]
INSTRUMENTS = ["LND", "FBF", "PCH"]
KEYPOINTS = ["TipLeft", "TipRight", "TipCenter", "Edge", "Head"]
SKELETON = [[1, 3], [2, 3], [3, 4], [4, 5]]
W, H = 320, 240


def categories(names):
    cats = []
    for name in names:
        cid = 1 + (TISSUES + INSTRUMENTS).index(name)
        c = {"id": cid, "name": name,
             "supercategory": "tissue" if name in TISSUES else "instrument"}
        if name in INSTRUMENTS:
            c["keypoints"] = KEYPOINTS
            c["skeleton"] = SKELETON
        cats.append(c)
    return cats


def blob(rng, cx, cy, r, n=None):
    """A star-shaped polygon around (cx, cy), coordinates rounded to 1/100 pixel."""
    n = n or int(rng.randint(5, 14))
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    radii = r * rng.uniform(0.55, 1.2, n)
    xy = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], 1).ravel()
    return [round(float(v), 2) for v in xy]


def rle_of(polys, h=H, w=W):
    return mask_utils.merge(mask_utils.frPyObjects(polys, h, w))


def compressed(rle):
    return {"size": list(rle["size"]), "counts": rle["counts"].decode("ascii")}


def uncompressed(rle):
    m = mask_utils.decode(rle).ravel(order="F")
    counts, value, run = [], 0, 0
    for p in m:
        if p != value:
            counts.append(run)
            run, value = 0, p
        run += 1
    counts.append(run)
    return {"size": list(rle["size"]), "counts": counts}


def jitter(rng, poly, s):
    return [round(float(v + rng.normal(0, s)), 2) for v in poly]


def score(rng, base):
    s = float(np.clip(base + rng.normal(0, 0.1), 0.01, 1.0))
    # Many ties: the stable-sort order of pycocotools then decides the curves.
    return round(s, 1) if rng.rand() < 0.5 else round(s, 4)


def tissue_objects(rng, img_id, ann_id, cat_ids, count):
    """Ground-truth tissues on one image and detections of them."""
    anns, dets = [], []
    for _ in range(count):
        cid = int(rng.choice(cat_ids))
        r = float(rng.choice([9, 14, 25, 40, 70]))
        cx, cy = rng.uniform(-10, W + 10), rng.uniform(-10, H + 10)
        polys = [blob(rng, cx, cy, r)]
        if rng.rand() < 0.2:  # a second part
            polys.append(blob(rng, cx + 1.8 * r, cy, r / 2))
        rle = rle_of(polys)
        area = float(mask_utils.area(rle))
        if area == 0:
            continue
        crowd = rng.rand() < 0.1
        kind = rng.rand()
        if crowd:
            seg = uncompressed(rle)
        elif kind < 0.2:
            seg = compressed(rle)
        elif kind < 0.3:
            seg = uncompressed(rle)
        else:
            seg = polys
        anns.append({"id": ann_id, "image_id": img_id, "category_id": cid,
                     "segmentation": seg, "area": area,
                     "bbox": [float(v) for v in mask_utils.toBbox(rle)],
                     "iscrowd": int(crowd)})
        ann_id += 1
        if rng.rand() < 0.15:  # missed
            continue
        for _ in range(int(rng.choice([1, 1, 1, 2]))):  # sometimes a duplicate
            dpolys = [jitter(rng, p, float(rng.choice([0.5, 2, 5]))) for p in polys]
            drle = rle_of(dpolys)
            if mask_utils.area(drle) == 0:
                continue
            dcid = cid if rng.rand() > 0.1 else int(rng.choice(cat_ids))  # wrong class
            dets.append({"image_id": img_id, "category_id": dcid, "segmentation": compressed(drle),
                         "bbox": [float(v) for v in mask_utils.toBbox(drle)],
                         "score": score(rng, 0.7)})
    for _ in range(int(rng.poisson(0.8))):  # false positives
        cid = int(rng.choice(cat_ids))
        drle = rle_of([blob(rng, rng.uniform(0, W), rng.uniform(0, H), float(rng.choice([8, 20, 50])))])
        if mask_utils.area(drle) == 0:
            continue
        dets.append({"image_id": img_id, "category_id": cid, "segmentation": compressed(drle),
                     "bbox": [float(v) for v in mask_utils.toBbox(drle)],
                     "score": score(rng, 0.35)})
    return anns, dets, ann_id


def instrument_keypoints(rng, x, y, w, h):
    pts = []
    for _ in KEYPOINTS:
        pts += [round(float(x + rng.uniform(0, w)), 2), round(float(y + rng.uniform(0, h)), 2),
                int(rng.choice([0, 1, 2, 2, 2]))]
    return pts


def instrument_objects(rng, img_id, ann_id, cat_ids, count):
    anns, dets = [], []
    for _ in range(count):
        cid = int(rng.choice(cat_ids))
        w, h = float(rng.choice([20, 45, 90, 150])) * rng.uniform(0.6, 1.2), float(rng.choice([20, 45, 90])) * rng.uniform(0.6, 1.2)
        x, y = rng.uniform(-5, W - w / 2), rng.uniform(-5, H - h / 2)
        bbox = [round(float(v), 2) for v in (x, y, w, h)]
        kpts = instrument_keypoints(rng, x, y, w, h)
        crowd = rng.rand() < 0.08
        if crowd or rng.rand() < 0.08:
            kpts = [0] * (3 * len(KEYPOINTS))
        nk = sum(1 for v in kpts[2::3] if v > 0)
        area = round(float(w * h * rng.uniform(0.4, 0.9)), 2)
        if rng.rand() < 0.05:
            area = 1024.0  # exactly on the small/medium border
        poly = [x, y + h / 2, x + w / 2, y, x + w, y + h / 2, x + w / 2, y + h]
        anns.append({"id": ann_id, "image_id": img_id, "category_id": cid, "bbox": bbox,
                     "area": area, "iscrowd": int(crowd), "keypoints": kpts, "num_keypoints": nk,
                     "segmentation": [[round(float(v), 2) for v in poly]]})
        ann_id += 1
        if rng.rand() < 0.15:
            continue
        noise = float(rng.choice([0.5, 2.0, 6.0]))
        dk = []
        for i in range(len(KEYPOINTS)):
            dk += [round(float(kpts[3 * i] + rng.normal(0, noise)) if kpts[3 * i + 2] else float(x + rng.uniform(0, w)), 2),
                   round(float(kpts[3 * i + 1] + rng.normal(0, noise)) if kpts[3 * i + 2] else float(y + rng.uniform(0, h)), 2),
                   round(float(rng.uniform(0, 1)), 3)]
        db = [round(float(v + rng.normal(0, noise)), 2) for v in bbox]
        db[2], db[3] = abs(db[2]) + 1, abs(db[3]) + 1
        dpoly = jitter(rng, poly, noise)
        dets.append({"image_id": img_id, "category_id": cid, "bbox": db, "keypoints": dk,
                     "segmentation": compressed(rle_of([dpoly])), "score": score(rng, 0.75)})
    for _ in range(int(rng.poisson(0.5))):
        cid = int(rng.choice(cat_ids))
        x, y, w, h = rng.uniform(0, W - 30), rng.uniform(0, H - 30), rng.uniform(10, 80), rng.uniform(10, 60)
        poly = [x, y, x + w, y, x + w, y + h, x, y + h]
        dets.append({"image_id": img_id, "category_id": cid,
                     "bbox": [round(float(v), 2) for v in (x, y, w, h)],
                     "keypoints": [round(float(v), 2) for v in instrument_keypoints(rng, x, y, w, h)],
                     "segmentation": compressed(rle_of([poly])), "score": score(rng, 0.3)})
    return anns, dets, ann_id


def make_dataset(rng, n_images, cat_names, tissues_per_image, instruments_per_image,
                 empty_every=7, first_ann_id=1):
    cats = categories(cat_names)
    tissue_ids = [c["id"] for c in cats if c["name"] in TISSUES]
    instrument_ids = [c["id"] for c in cats if c["name"] in INSTRUMENTS]
    images, anns, dets = [], [], []
    ann_id = first_ann_id
    for i in range(n_images):
        img_id = 100 + 3 * i  # ids are not positions
        images.append({"id": img_id, "width": W, "height": H, "file_name": "frame_%05d.png" % i})
        if i % empty_every == 3:
            continue  # an empty image: no ground truth, no detections
        if tissue_ids:
            a, d, ann_id = tissue_objects(rng, img_id, ann_id, tissue_ids, int(rng.randint(0, tissues_per_image + 1)))
            anns += a
            dets += d
        if instrument_ids:
            a, d, ann_id = instrument_objects(rng, img_id, ann_id, instrument_ids, int(rng.randint(0, instruments_per_image + 1)))
            anns += a
            dets += d
    gt = {"info": {"description": "dissect-perception COCO fixture", "version": "1"},
          "images": images, "categories": cats, "annotations": anns}
    return gt, dets


def crowded_dataset(rng):
    cats = categories(["pig_liver", "LND"])
    images, anns, dets = [], [], []
    ann_id = 1
    for i in range(3):
        img_id = i + 1
        images.append({"id": img_id, "width": W, "height": H, "file_name": "crowd_%d.png" % i})
        for _ in range(3):
            a, d, ann_id = tissue_objects(rng, img_id, ann_id, [3], 12)
            anns += a
            dets += d
        for _ in range(110):
            drle = rle_of([blob(rng, rng.uniform(0, W), rng.uniform(0, H), float(rng.choice([6, 12, 30])))])
            if mask_utils.area(drle) == 0:
                continue
            dets.append({"image_id": img_id, "category_id": 3, "segmentation": compressed(drle),
                         "bbox": [float(v) for v in mask_utils.toBbox(drle)],
                         "score": score(rng, 0.5)})
        a, d, ann_id = instrument_objects(rng, img_id, ann_id, [5], 10)
        anns += a
        dets += d
        for _ in range(4):  # repeated guesses around every instrument
            for g in a:
                x, y, w, h = g["bbox"]
                k = [round(float(v + rng.normal(0, 4)), 2) if j % 3 != 2 else 1.0
                     for j, v in enumerate(g["keypoints"])]
                dets.append({"image_id": img_id, "category_id": 5,
                             "bbox": [x + float(rng.normal(0, 3)), y, w, h], "keypoints": k,
                             "segmentation": compressed(rle_of([[x, y, x + w, y, x + w, y + h, x, y + h]])),
                             "score": score(rng, 0.5)})
    # Shuffle so that per-image order comes only from the score sort.
    dets = [dets[i] for i in rng.permutation(len(dets))]
    return {"images": images, "categories": cats, "annotations": anns}, dets


def run_eval(gt_path, dt_path, iou_type, sigmas=None):
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(gt_path)
        dt = gt.loadRes(dt_path)
        e = COCOeval(gt, dt, iou_type)
        if iou_type == "keypoints":
            e.params.catIds = sorted(c["id"] for c in gt.dataset["categories"] if c.get("keypoints"))
            e.params.kpt_oks_sigmas = np.array(sigmas if sigmas is not None else [0.025] * len(KEYPOINTS))
        e.evaluate()
        e.accumulate()
        e.summarize()
    prec = e.eval["precision"]
    per_cat = []
    for k, cid in enumerate(e.params.catIds):
        p = prec[:, :, k, 0, -1]
        p = p[p > -1]
        per_cat.append([int(cid), float(np.mean(p)) if p.size else -1.0])
    return [float(s) for s in e.stats], per_cat


def write(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f, separators=(",", ":"))


def polygons_fixture(rng):
    cases = []
    specials = [
        [1, 1, 5, 1, 3, 4],
        [0, 0, 10, 0, 10, 10, 0, 10],
        [0.5, 0.5, 9.5, 0.5, 9.5, 9.5, 0.5, 9.5],
        [-5, -5, 25, -3, 22, 30, -4, 18],  # beyond the image
        [2.1, 2.1, 2.1, 2.1, 8.3, 2.4, 8.3, 2.4, 5.0, 9.9],  # repeated vertices
        [0, 0, 12, 12, 12, 0, 0, 12],  # self-intersecting bow tie
        [3, 3, 3.05, 3.05, 3.1, 3.0],  # sub-pixel
        [19.99, 0, 19.99, 15, 10, 15],  # on the right edge
        [-1000, -1000, 1020, -1000, 1020, 1015, -1000, 1015],  # covers everything
    ]
    for poly in specials:
        rle = mask_utils.frPyObjects([poly], 15, 20)[0]
        cases.append({"height": 15, "width": 20, "polygons": [poly],
                      "counts": rle["counts"].decode("ascii"),
                      "area": int(mask_utils.area(rle)),
                      "bbox": [float(v) for v in mask_utils.toBbox(rle)]})
    for _ in range(60):
        h, w = int(rng.randint(5, 60)), int(rng.randint(5, 60))
        polys = [blob(rng, rng.uniform(-5, w + 5), rng.uniform(-5, h + 5), float(rng.uniform(1, 30)))
                 for _ in range(int(rng.choice([1, 1, 2, 3])))]
        rle = rle_of(polys, h, w)
        cases.append({"height": h, "width": w, "polygons": polys,
                      "counts": rle["counts"].decode("ascii"),
                      "area": int(mask_utils.area(rle)),
                      "bbox": [float(v) for v in mask_utils.toBbox(rle)]})
    return cases


def make_fixtures():
    rng = np.random.RandomState(20240301)
    os.makedirs(OUT, exist_ok=True)
    write(os.path.join(OUT, "polygons.json"), polygons_fixture(rng))
    cases = []

    def add(fixture, gt, result_files, iou_types, sigmas=None):
        d = os.path.join(OUT, fixture)
        os.makedirs(d, exist_ok=True)
        write(os.path.join(d, "gt.json"), gt)
        for name, dets in result_files.items():
            write(os.path.join(d, name), dets)
            for iou_type in iou_types[name]:
                stats, per_cat = run_eval(os.path.join(d, "gt.json"), os.path.join(d, name), iou_type, sigmas)
                cases.append({"fixture": fixture, "dt": name, "iou_type": iou_type,
                              "kpt_sigmas": sigmas if iou_type == "keypoints" else None,
                              "stats": stats, "per_category": per_cat})

    # 1. Tissues only: polygon, compressed and uncompressed RLE ground truth, crowd regions.
    gt, dets = make_dataset(rng, 30, TISSUES, 4, 0)
    no_box = [{k: v for k, v in d.items() if k != "bbox"} for d in dets]  # mask-area rule
    add("tissues", gt, {"dt_segm.json": dets, "dt_segm_nobox.json": no_box},
        {"dt_segm.json": ["bbox", "segm"], "dt_segm_nobox.json": ["bbox", "segm"]})

    # 2. Instruments only: keypoints with visibility, unlabelled instances, crowd.
    gt, dets = make_dataset(rng, 40, INSTRUMENTS, 0, 3, first_ann_id=1)
    kp_only = [{"image_id": d["image_id"], "category_id": d["category_id"],
                "keypoints": d["keypoints"], "score": d["score"]} for d in dets]  # extent rule
    add("instruments", gt, {"dt_kpts.json": dets, "dt_kpts_only.json": kp_only},
        {"dt_kpts.json": ["bbox", "segm", "keypoints"], "dt_kpts_only.json": ["bbox", "keypoints"]})

    # 3. The paper's full label set; one category without detections, one without ground
    #    truth, a ground truth with id 0, per-keypoint sigmas.
    gt, dets = make_dataset(rng, 50, TISSUES + INSTRUMENTS, 3, 2, empty_every=9, first_ann_id=0)
    pch = 1 + (TISSUES + INSTRUMENTS).index("PCH")
    gall = 1 + (TISSUES + INSTRUMENTS).index("pig_gallbladder")
    dets = [d for d in dets if d["category_id"] != pch]
    gt["annotations"] = [a for a in gt["annotations"] if a["category_id"] != gall]
    # pycocotools cannot tell a match to id 0 from no match; give id 0 to a large (so most
    # likely detected) object to pin that behaviour down.
    free = 1 + max(a["id"] for a in gt["annotations"])
    for a in gt["annotations"]:
        if a["id"] == 0:
            a["id"] = free
    max(gt["annotations"], key=lambda a: (not a["iscrowd"], a["area"]))["id"] = 0
    for d in dets[::5]:
        if "keypoints" not in d:
            d["category_id"] = gall  # detections of a category without ground truth
    for a in gt["annotations"][1::6]:
        a["ignore"] = 1  # pycocotools overwrites this with iscrowd, so it must change nothing
    for d in dets[1::7]:
        s = d["segmentation"]
        d["segmentation"] = uncompressed({"size": s["size"], "counts": s["counts"].encode()})
    for d in dets[2::7]:
        x, y, w, h = d["bbox"]
        d["segmentation"] = [[x, y, x + w, y, x + w, y + h, x, y + h]]  # polygon results
    order = rng.permutation(len(gt["images"]))
    gt["images"] = [gt["images"][i] for i in order]  # ids are sorted by the evaluation, not here
    gt["categories"] = gt["categories"][::-1]
    add("mixed", gt, {"dt_all.json": dets}, {"dt_all.json": ["bbox", "segm", "keypoints"]},
        sigmas=[0.025, 0.025, 0.035, 0.05, 0.06])

    # 4. Crowded frames: more than 100 mask detections and more than 20 keypoint detections
    #    per image and category, so the maxDets cut-offs (1, 10, 100; 20) matter.
    gt, dets = crowded_dataset(rng)
    add("crowded", gt, {"dt_many.json": dets}, {"dt_many.json": ["bbox", "segm", "keypoints"]})

    write(os.path.join(OUT, "expected.json"), {
        "generator": "scripts/make_coco_fixtures.py",
        "pycocotools": importlib.metadata.version("pycocotools"),
        "numpy": np.__version__,
        "cases": cases})
    print("wrote %d cases to %s" % (len(cases), os.path.normpath(OUT)))


def bench(directory):
    gt_path = os.path.join(directory, "gt.json")
    for iou_type in ["bbox", "segm", "keypoints"]:
        dt_path = os.path.join(directory, "dt_keypoints.json" if iou_type == "keypoints" else "dt.json")
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            gt = COCO(gt_path)
            dt = gt.loadRes(dt_path)
            t1 = time.perf_counter()
            e = COCOeval(gt, dt, iou_type)
            if iou_type == "keypoints":
                e.params.catIds = sorted(c["id"] for c in gt.dataset["categories"] if c.get("keypoints"))
                e.params.kpt_oks_sigmas = np.array([0.025] * len(KEYPOINTS))
            e.evaluate()
            e.accumulate()
            e.summarize()
        t2 = time.perf_counter()
        print("pycocotools %-9s load %.3f s, evaluate+accumulate+summarize %.3f s"
              % (iou_type, t1 - t0, t2 - t1))
        print("          stats [%s]" % ", ".join("%.6f" % s for s in e.stats))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench", metavar="DIR", help="time pycocotools on DIR/gt.json + DIR/dt.json")
    args = ap.parse_args()
    if args.bench:
        bench(args.bench)
    else:
        make_fixtures()
