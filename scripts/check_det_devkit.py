#!/usr/bin/env python3
"""Checks our nuScenes detection metric against the official devkit's DetectionEval.

Usage:  pip install nuscenes-devkit
        python3 scripts/check_det_devkit.py DATA_DIR [--bin target/release/bdc-occ]
                [--predictions results_nusc.json] [--split val] [--seed 0] [--write-predictions P]

DATA_DIR is a nuScenes-layout dataset with annotations (the synthetic world's `bdc-occ synth`
writes them). Without --predictions the script makes its own from the devkit's ground truth,
perturbed the way a detector errs (centre, size, yaw and velocity noise, wrong attributes,
missed boxes, duplicates, false positives, confused classes, scores loosely tied to the
error, some tied scores), so that every branch of the metric is exercised.

Both sides read the same results file: the devkit's `DetectionEval(...).evaluate()` (its own
load_gt, add_center_dist, filter_eval_boxes, accumulate, calc_ap, calc_tp) and
`bdc-occ score --task det --json`. Every number (AP per class and threshold, the TP errors per
class, mAP, mATE..mAAE, NDS) must agree within 1e-6; NaN must be NaN on both. Exit status 1
otherwise.

The devkit maps only its predefined splits to scenes, and a `val` split only to a version
named *trainval*; the script hands it DATA_DIR/splits.json for the split and the version name
it expects, and changes nothing else.
"""
import argparse, json, math, os, random, subprocess, sys, tempfile

import numpy as np
from pyquaternion import Quaternion
import nuscenes.eval.common.loaders as loaders
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.loaders import load_gt
from nuscenes.eval.detection.constants import DETECTION_NAMES, TP_METRICS
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.nuscenes import NuScenes

REL_ATTRS = {
    "pedestrian": ["pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"],
    "bicycle": ["cycle.with_rider", "cycle.without_rider"],
    "motorcycle": ["cycle.with_rider", "cycle.without_rider"],
    "car": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "bus": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "construction_vehicle": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "trailer": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "truck": ["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
    "barrier": [],
    "traffic_cone": [],
}


def open_dataset(data, split):
    version = next(d for d in sorted(os.listdir(data)) if os.path.isfile(os.path.join(data, d, "sample.json")))
    nusc = NuScenes(version=version, dataroot=data, verbose=False)
    with open(os.path.join(data, "splits.json")) as f:
        splits = json.load(f)
    loaders.create_splits_scenes = lambda verbose=False: {"val": splits[split], "train": splits.get("train", [])}
    nusc.version = "v1.0-trainval"
    return nusc


def perturbed_predictions(gt, rng):
    """Results records from the ground truth boxes, with a detector's kinds of error."""
    results = {}
    for token in gt.sample_tokens:
        out = []
        for b in gt[token]:
            if rng.random() < 0.15:
                continue  # missed
            copies = 2 if rng.random() < 0.1 else 1  # duplicates
            for _ in range(copies):
                err = abs(rng.gauss(0, 0.8))
                ang = rng.uniform(0, 2 * math.pi)
                t = [b.translation[0] + err * math.cos(ang), b.translation[1] + err * math.sin(ang), b.translation[2] + rng.gauss(0, 0.2)]
                size = [max(0.05, s * math.exp(rng.gauss(0, 0.15))) for s in b.size]
                yaw = Quaternion(b.rotation).yaw_pitch_roll[0] + (math.pi if rng.random() < 0.1 else rng.gauss(0, 0.2))
                q = Quaternion(axis=[0, 0, 1], radians=yaw).elements.tolist()
                v = [0.0 if math.isnan(x) else x for x in b.velocity]
                vel = [v[0] + rng.gauss(0, 0.5), v[1] + rng.gauss(0, 0.5)]
                name = b.detection_name if rng.random() > 0.05 else rng.choice(DETECTION_NAMES)
                attrs = REL_ATTRS[name]
                attr = (b.attribute_name if rng.random() < 0.7 and b.attribute_name in attrs else rng.choice(attrs)) if attrs else ""
                score = round(max(0.01, min(0.99, 1.0 / (1.0 + err) + rng.gauss(0, 0.1))), 2)  # rounded: ties happen
                out.append(dict(sample_token=token, translation=t, size=size, rotation=q, velocity=vel,
                                detection_name=name, detection_score=score, attribute_name=attr))
        for _ in range(rng.randrange(0, 4)):  # false positives near the ego's boxes
            if not gt[token]:
                break
            ref = rng.choice(gt[token])
            name = rng.choice(DETECTION_NAMES)
            attrs = REL_ATTRS[name]
            out.append(dict(sample_token=token,
                            translation=[ref.translation[0] + rng.uniform(-20, 20), ref.translation[1] + rng.uniform(-20, 20), ref.translation[2]],
                            size=[rng.uniform(0.4, 3), rng.uniform(0.4, 10), rng.uniform(0.5, 3)],
                            rotation=Quaternion(axis=[0, 0, 1], radians=rng.uniform(-math.pi, math.pi)).elements.tolist(),
                            velocity=[rng.gauss(0, 2), rng.gauss(0, 2)], detection_name=name,
                            detection_score=round(rng.uniform(0.01, 0.6), 2), attribute_name=rng.choice(attrs) if attrs else ""))
        results[token] = out[:500]
    meta = dict(use_camera=True, use_lidar=False, use_radar=False, use_map=False, use_external=False)
    return dict(meta=meta, results=results)


def same(a, b):
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None or (isinstance(b, float) and math.isnan(b))
    return b is not None and not (isinstance(b, float) and math.isnan(b)) and abs(a - b) <= 1e-6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--bin", default="target/release/bdc-occ")
    ap.add_argument("--predictions")
    ap.add_argument("--write-predictions", help="keep the generated predictions here")
    ap.add_argument("--split", default="val")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    nusc = open_dataset(a.data, a.split)
    tmp = tempfile.mkdtemp(prefix="det-devkit-")
    pred_path = a.predictions
    if pred_path is None:
        gt = load_gt(nusc, "val", DetectionBox)
        pred_path = a.write_predictions or os.path.join(tmp, "results_nusc.json")
        with open(pred_path, "x") as f:
            json.dump(perturbed_predictions(gt, random.Random(a.seed)), f)
    cfg = config_factory("detection_cvpr_2019")
    ev = DetectionEval(nusc, cfg, pred_path, eval_set="val", output_dir=tmp, verbose=False)
    theirs, _ = ev.evaluate()
    t = theirs.serialize()

    ours_path = os.path.join(tmp, "ours.json")
    subprocess.check_call([a.bin, "score", "--task", "det", "--data", a.data, "--predictions", pred_path,
                           "--split", a.split, "--json", ours_path], stdout=subprocess.DEVNULL)
    with open(ours_path) as f:
        o = json.load(f)

    problems, compared, largest = [], 0, 0.0
    def check(what, x, y):
        nonlocal compared, largest
        compared += 1
        if not same(x, y):
            problems.append(f"{what}: devkit {x}, ours {y}")
        elif x is not None and y is not None and not (isinstance(x, float) and math.isnan(x)):
            largest = max(largest, abs(x - y))
    for c in DETECTION_NAMES:
        for th, v in t["label_aps"][c].items():
            check(f"AP {c} @{th}", v, o["label_aps"][c][str(float(th))])
        for m in TP_METRICS:
            check(f"{m} {c}", t["label_tp_errors"][c][m], o["label_tp_errors"][c][m])
        check(f"mean AP {c}", t["mean_dist_aps"][c], o["mean_dist_aps"][c])
    for m in TP_METRICS:
        check(f"mean {m}", t["tp_errors"][m], o["tp_errors"][m])
        check(f"score {m}", t["tp_scores"][m], o["tp_scores"][m])
    check("mAP", t["mean_ap"], o["mean_ap"])
    check("NDS", t["nd_score"], o["nd_score"])
    n_pred = sum(len(v) for v in json.load(open(pred_path))["results"].values())
    print(f"{compared} numbers compared ({n_pred} predicted boxes), largest difference {largest:.1e}: "
          f"mAP {t['mean_ap']:.4f}, NDS {t['nd_score']:.4f} (devkit)")
    for p in problems:
        print("MISMATCH", p)
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
