#!/usr/bin/env python3
"""Checks that the official nuScenes devkit opens a dataset folder and agrees with our reader.

Usage:  pip install nuscenes-devkit numpy
        python3 scripts/check_devkit.py DATA_DIR [--bin target/release/bdc-occ] [--version v1.0-synth]

It loads DATA_DIR with `NuScenes(version=..., dataroot=DATA_DIR)`, asks `bdc-occ data-info`
what our reader sees, and compares, for every key-frame sample: the six camera files, their
timestamps, intrinsics, sensor->ego and ego->global transforms (from the devkit's
sample_data / calibrated_sensor / ego_pose records), and that labels.npz loads in numpy with
uint8 arrays of one shape. Exit status 1 on any disagreement.
"""
import argparse, json, os, subprocess, sys
import numpy as np
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion

CAMS = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]


def pose(rotation, translation):
    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation).rotation_matrix
    m[:3, 3] = translation
    return m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--bin", default="target/release/bdc-occ")
    ap.add_argument("--version", default=None)
    a = ap.parse_args()
    version = a.version or next(d for d in sorted(os.listdir(a.data)) if os.path.isfile(os.path.join(a.data, d, "sample.json")))
    nusc = NuScenes(version=version, dataroot=a.data, verbose=False)
    cmd = [a.bin, "data-info", "--data", a.data, "--version", version]
    ours = {s["token"]: s for s in json.loads(subprocess.check_output(cmd))}
    problems = []
    if len(ours) != len(nusc.sample):
        problems.append(f"{len(ours)} samples in ours, {len(nusc.sample)} in the devkit")
    for sample in nusc.sample:
        mine = ours.get(sample["token"])
        if mine is None:
            problems.append(f"sample {sample['token']} missing from ours")
            continue
        if mine["timestamp"] != sample["timestamp"]:
            problems.append(f"sample {sample['token']}: timestamp")
        for cam, ocam in zip(CAMS, mine["cameras"]):
            sd = nusc.get("sample_data", sample["data"][cam])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            checks = {
                "channel": ocam["channel"] == cam,
                "file": os.path.normpath(ocam["image"]) == os.path.normpath(os.path.join(a.data, sd["filename"])),
                "file exists": os.path.isfile(os.path.join(a.data, sd["filename"])),
                "timestamp": ocam["timestamp"] == sd["timestamp"],
                "intrinsic": np.allclose(ocam["intrinsic"], cs["camera_intrinsic"], atol=1e-9),
                "sensor2ego": np.allclose(ocam["sensor2ego"], pose(cs["rotation"], cs["translation"]), atol=1e-9),
                "ego2global": np.allclose(ocam["ego2global"], pose(ep["rotation"], ep["translation"]), atol=1e-9),
            }
            problems += [f"sample {sample['token']} {cam}: {k} disagrees" for k, ok in checks.items() if not ok]
        labels = np.load(mine["labels"])
        arrays = [labels[k] for k in ("semantics", "mask_lidar", "mask_camera")]
        if any(x.dtype != np.uint8 or x.shape != arrays[0].shape or x.ndim != 3 for x in arrays):
            problems.append(f"sample {sample['token']}: labels.npz dtypes/shapes")
    for p in problems[:20]:
        print("MISMATCH", p)
    print(f"devkit opened {version}: {len(nusc.scene)} scenes, {len(nusc.sample)} samples, "
          f"{len(nusc.sample_data)} sample_data; {len(problems)} disagreement(s)")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
