#!/usr/bin/env python3
"""Recomputes a run's Occ3D mIoU from its saved predictions, independently of bdc-occ.

Usage:  pip install numpy
        python3 scripts/score_predictions.py DATA_DIR PRED_DIR [--split val] [--no-camera-mask]

DATA_DIR is the dataset root (`splits.json`, `v1.0-*/sample.json`, `scene.json`,
`gts/<scene>/<token>/labels.npz`); PRED_DIR holds `<token>/pred.npz` with `semantics`
uint8 (X, Y, Z), as `bdc-occ eval --save-predictions` and `bdc-occ demo` write them.

The metric is the Occ3D-nuScenes one (the official `Metric_mIoU`): over the camera-visible
voxels of every sample of the split, a confusion matrix of the 18 labels, per-class
IoU = TP / (TP + FP + FN) for classes 0..16 (free, 17, is left out), and their mean.
A class that occurs neither in the labels nor in the predictions is NaN and left out of the
mean (nanmean). It prints the per-class table, the mean over the ten object classes and the
mIoU; exit status 1 when a prediction is missing.
"""
import argparse, glob, json, os, sys
import numpy as np

CLASSES = ["others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
           "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
           "vegetation", "free"]
OBJECTS = ["barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian", "traffic_cone",
           "trailer", "truck"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("predictions")
    ap.add_argument("--split", default="val")
    ap.add_argument("--no-camera-mask", action="store_true")
    a = ap.parse_args()
    splits = json.load(open(os.path.join(a.data, "splits.json")))
    scenes_wanted = set(splits[a.split])
    version = [d for d in os.listdir(a.data) if d.startswith("v1.0-")][0]
    scenes = {s["token"]: s["name"] for s in json.load(open(os.path.join(a.data, version, "scene.json")))}
    samples = [s for s in json.load(open(os.path.join(a.data, version, "sample.json")))
               if scenes[s["scene_token"]] in scenes_wanted]
    conf = np.zeros((18, 18), dtype=np.int64)
    for s in samples:
        gt = np.load(os.path.join(a.data, "gts", scenes[s["scene_token"]], s["token"], "labels.npz"))
        pred_path = os.path.join(a.predictions, s["token"], "pred.npz")
        if not os.path.exists(pred_path):
            print(f"missing prediction {pred_path}", file=sys.stderr)
            sys.exit(1)
        pred = np.load(pred_path)["semantics"]
        sem = gt["semantics"]
        if pred.shape != sem.shape:
            print(f"{pred_path}: shape {pred.shape}, labels {sem.shape}", file=sys.stderr)
            sys.exit(1)
        mask = np.ones_like(sem, dtype=bool) if a.no_camera_mask else gt["mask_camera"].astype(bool)
        conf += np.bincount(sem[mask].astype(np.int64) * 18 + pred[mask].astype(np.int64), minlength=18 * 18).reshape(18, 18)
    tp = np.diag(conf).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = tp / (conf.sum(0) + conf.sum(1) - tp)
    for k in range(17):
        print(f"{CLASSES[k]:<24} {100 * iou[k]:6.2f}")
    objects = np.nanmean([iou[CLASSES.index(c)] for c in OBJECTS])
    print(f"{'objects (10 classes)':<24} {100 * objects:6.2f}")
    print(f"{'mIoU':<24} {100 * np.nanmean(iou[:17]):6.2f}")
    print(f"{len(samples)} samples of split {a.split}")


if __name__ == "__main__":
    main()
