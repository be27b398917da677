#!/usr/bin/env python3
"""RayIoU of saved predictions, transcribed from the official code, to check `bdc-occ score`.

Usage:  pip install numpy
        python3 scripts/rayiou_reference.py DATA_DIR PRED_DIR [--split val] [--compare score.json]

A line-by-line NumPy transcription (no torch, no CUDA) of the RayIoU that SparseOcc introduced
and FlashOcc ships (FlashOcc commit in /work/.mirror: `projects/mmdet3d_plugin/core/evaluation/
ray_metrics.py`, `projects/mmdet3d_plugin/datasets/ego_pose_dataset.py`, `lib/dvr/dvr.cu`):

- origins (ego_pose_dataset.py `__getitem__`): every frame of the sample's scene, its lidar
  position in the reference lidar frame (float32), then in the reference ego frame; kept when
  |x| < 39 and |y| < 39; at most 8, `round(linspace(0, n - 1, 8))`;
- rays (`generate_lidar_rays`): 39 pitches x 360 azimuths, float32;
- casting (`process_one_sample` + `render_forward_cuda_kernel` in "test" phase): origin and
  end point `((p - offset) / scaler).float()` in voxel units, the Amanatides-Woo traversal in
  double, at most 1001 steps, stop after leaving the grid; the first voxel with occupancy > 0.5
  gives the distance where the ray leaves it (float32) and its class; none: the last voxel
  inside; never inside: distance -1 and voxel (0, 0, 0); `pred_dist *= _voxel_size` in float32;
- scoring (`main` + `calc_metrics`): rays whose ground truth is free are dropped; per class,
  TP at threshold t when both classes agree and the float32 |depth difference| < t, for
  t in 1, 2, 4; IoU = TP / (GT + P - TP) over the 17 semantic classes; RayIoU = nanmean.

The official code fixes the grid at 200 x 200 x 16 cells of 0.4 m from (-40, -40, -1). This
script takes the grid from the dataset's `synth.json` when there is one (the synthetic world's
coarse 2 m x 2 m x 0.4 m grid) and otherwise uses the official one. For non-cubic cells the
official code has no distance in metres; this script converts the voxel-unit distance with the
length of one voxel-unit step along the ray, |d * voxel| (exactly the voxel size for cubes),
which is what bdc-occ does too (crates/bdc-data/src/rayiou.rs).

With --compare, the RayIoU fields of a `bdc-occ score --metric rayiou --json` (or `eval`) file
are compared with this script's; exit status 1 when any differs by more than 1e-9.
"""
import argparse, json, math, os, sys
import numpy as np

CLASSES = ["others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
           "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
           "vegetation", "free"]
FREE = len(CLASSES) - 1
MAX_STEP = 1000  # dvr.cu: #define MAX_STEP 1000
DBL_MAX = np.finfo(np.float64).max


def quat_matrix(q):
    """pyquaternion's `Quaternion(q).rotation_matrix` (q = [w, x, y, z], normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def trans_matrix(t, q):
    tm = np.eye(4)
    tm[:3, :3] = quat_matrix(q)
    tm[:3, 3] = t
    return tm


def generate_lidar_rays():
    pitch_angles = []
    for k in range(10):
        pitch_angles.append(-(math.pi / 2 - math.atan(k + 1)))
    while pitch_angles[-1] < 0.21:
        pitch_angles.append(pitch_angles[-1] + (pitch_angles[-1] - pitch_angles[-2]))
    rays = []
    for p in pitch_angles:
        for a in np.arange(0, 360, 1):
            a = np.deg2rad(a)
            rays.append((np.cos(p) * np.cos(a), np.cos(p) * np.sin(a), np.sin(p)))
    return np.array(rays, dtype=np.float32)


def origins_of(infos, ref_index):
    """EgoPoseDataset.__getitem__: the ray origins of `infos[ref_index]` (its scene's frames)."""
    ref = infos[ref_index]
    ref_lidar_from_global = np.linalg.inv(ref["global_from_ego"].dot(ref["ego_from_lidar"]))
    out = []
    for i, info in enumerate(infos):
        if i == ref_index:
            origin_tf = np.array([0.0, 0.0, 0.0], dtype=np.float32)
        else:
            global_from_curr = info["global_from_ego"].dot(info["ego_from_lidar"])
            ref_from_curr = ref_lidar_from_global.dot(global_from_curr)
            origin_tf = np.array(ref_from_curr[:3, 3], dtype=np.float32)
        pad = np.ones([4])
        pad[:3] = origin_tf
        origin_tf = np.dot(ref["ego_from_lidar"][:3], pad.T).T
        if np.abs(origin_tf[0]) < 39 and np.abs(origin_tf[1]) < 39:
            out.append(origin_tf)
    if len(out) > 8:
        idx = np.round(np.linspace(0, len(out) - 1, 8)).astype(np.int64)
        out = [out[i] for i in idx]
    return np.stack(out)


def render(sem, origin, rays, lower, voxel, raw=False):
    """render_forward_cuda_kernel ("test") for every ray at once: (distance m float32, class);
    `raw`: the kernel's own outputs, (distance in voxel units float32, voxel index (x, y, z))."""
    dims = np.array(sem.shape)
    occupied = sem != FREE  # occ_pred: 1 below free, 0 for free; sigma > 0.5
    offset = np.asarray(lower, dtype=np.float32).astype(np.float64)
    scaler = np.asarray(voxel, dtype=np.float32).astype(np.float64)
    # ((lidar_origin - offset) / scaler).float(); lidar_endpts = lidar_rays + lidar_origin (float64).
    o = ((origin[None, :] - offset) / scaler).astype(np.float32).astype(np.float64)
    e = ((rays.astype(np.float64) + origin[None, :] - offset) / scaler).astype(np.float32).astype(np.float64)
    r = e - o
    gt_d = np.sqrt(r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1] + r[:, 2] * r[:, 2])
    d = r / gt_d[:, None]
    n = len(rays)
    step = np.where(d >= 0, 1, -1)
    v = np.broadcast_to(np.trunc(o).astype(np.int64), (n, 3)).copy()
    with np.errstate(divide="ignore"):
        t_max = np.where(d != 0, ((v + np.where(step < 0, 0, 1)) - o) / d, DBL_MAX)
        t_delta = np.where(d != 0, step / d, DBL_MAX)
    active = np.ones(n, dtype=bool)
    was_inside = np.zeros(n, dtype=bool)
    found = np.zeros(n, dtype=bool)
    dist = np.full(n, -1.0)  # pred_dist = -torch::ones
    coord = np.zeros((n, 3), dtype=np.int64)  # coord_index = torch::zeros
    rows = np.arange(n)
    for _ in range(MAX_STEP + 1):
        inside = np.all((v >= 0) & (v < dims), axis=1)
        active &= inside | ~was_inside  # `else if (was_inside) break;`
        if not active.any():
            break
        was_inside |= inside
        here = v.copy()
        tx, ty, tz = t_max[:, 0], t_max[:, 1], t_max[:, 2]
        axis = np.where(tx < ty, np.where(tx < tz, 0, 2), np.where(ty < tz, 1, 2))
        s = t_max[rows, axis]
        upd = active
        v[rows[upd], axis[upd]] += step[rows[upd], axis[upd]]
        t_max[rows[upd], axis[upd]] += t_delta[rows[upd], axis[upd]]
        rec = active & inside & ~found
        hx = np.clip(here, 0, dims - 1)
        occ = occupied[hx[:, 0], hx[:, 1], hx[:, 2]]
        # The first occupied voxel of the path, else the last one inside.
        dist = np.where(rec, s, dist)
        coord = np.where(rec[:, None], here, coord)
        found |= rec & occ
    if raw:
        return dist.astype(np.float32), coord
    if voxel[0] == voxel[1] == voxel[2]:
        scale = np.float32(voxel[0])
    else:
        scale = np.sqrt(((d * np.asarray(voxel, dtype=np.float64)) ** 2).sum(1)).astype(np.float32)
    dist32 = dist.astype(np.float32) * scale
    return dist32.astype(np.float32), sem[coord[:, 0], coord[:, 1], coord[:, 2]]


def load_tables(data):
    version = [d for d in os.listdir(data) if d.startswith("v1.0-")][0]
    t = lambda name: json.load(open(os.path.join(data, version, name + ".json")))
    return version, {k: t(k) for k in ["scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor"]}


def dataset_grid(data):
    """The synthetic world's grid (`synth.json`), else the official one: (lower corner, cell size)."""
    synth = os.path.join(data, "synth.json")
    if os.path.exists(synth):
        g = json.load(open(synth))["grid"]
        return [g["x"][0], g["y"][0], g["z"][0]], [g["x"][2], g["y"][2], g["z"][2]]
    return [-40.0, -40.0, -1.0], [0.4, 0.4, 0.4]  # ray_metrics.py: _pc_range, _voxel_size


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("predictions")
    ap.add_argument("--split", default="val")
    ap.add_argument("--compare")
    a = ap.parse_args()
    _, t = load_tables(a.data)
    lower, voxel = dataset_grid(a.data)
    splits = json.load(open(os.path.join(a.data, "splits.json")))
    wanted = set(splits[a.split])
    channel = {s["token"]: s["channel"] for s in t["sensor"]}
    calib = {c["token"]: c for c in t["calibrated_sensor"]}
    ego = {e["token"]: e for e in t["ego_pose"]}
    lidar_sd = {sd["sample_token"]: sd for sd in t["sample_data"]
                if sd.get("is_key_frame", True) and channel[calib[sd["calibrated_sensor_token"]]["sensor_token"]] == "LIDAR_TOP"}
    samples = {s["token"]: s for s in t["sample"]}
    rays = generate_lidar_rays()
    gt_cnt = np.zeros(len(CLASSES))
    pred_cnt = np.zeros(len(CLASSES))
    tp_cnt = np.zeros((3, len(CLASSES)))
    n_samples = 0
    for scene in t["scene"]:
        if scene["name"] not in wanted:
            continue
        tokens, tok = [], scene["first_sample_token"]
        while tok:
            tokens.append(tok)
            tok = samples[tok]["next"]
        infos = []
        for tok in tokens:
            sd = lidar_sd[tok]
            c, e = calib[sd["calibrated_sensor_token"]], ego[sd["ego_pose_token"]]
            infos.append({"ego_from_lidar": trans_matrix(c["translation"], c["rotation"]),
                          "global_from_ego": trans_matrix(e["translation"], e["rotation"])})
        for i, tok in enumerate(tokens):
            gt = np.load(os.path.join(a.data, "gts", scene["name"], tok, "labels.npz"))["semantics"]
            pred = np.load(os.path.join(a.predictions, tok, "pred.npz"))["semantics"]
            pcd_pred, pcd_gt = [], []
            for origin in origins_of(infos, i):
                pcd_pred.append(render(pred, origin, rays, lower, voxel))
                pcd_gt.append(render(gt, origin, rays, lower, voxel))
            dp = np.concatenate([p[0] for p in pcd_pred]); lp = np.concatenate([p[1] for p in pcd_pred])
            dg = np.concatenate([p[0] for p in pcd_gt]); lg = np.concatenate([p[1] for p in pcd_gt])
            valid = lg != FREE
            dp, lp, dg, lg = dp[valid], lp[valid], dg[valid], lg[valid]
            l1 = np.abs(dp - dg)  # float32
            for j, th in enumerate([1, 2, 4]):
                for c in range(len(CLASSES)):
                    mg, mp = lg == c, lp == c
                    if j == 0:
                        gt_cnt[c] += mg.sum()
                        pred_cnt[c] += mp.sum()
                    tp_cnt[j][c] += (mg & mp & (l1 < th)).sum()
            n_samples += 1
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = [(tp_cnt[j] / (gt_cnt + pred_cnt - tp_cnt[j]))[:-1] for j in range(3)]
    res = {"RayIoU": 100 * np.nanmean(iou), "RayIoU@1": 100 * np.nanmean(iou[0]),
           "RayIoU@2": 100 * np.nanmean(iou[1]), "RayIoU@4": 100 * np.nanmean(iou[2])}
    print(f"{n_samples} samples, grid from {lower} at {voxel} m")
    for c in range(FREE):
        print(f"{CLASSES[c]:<24} " + "  ".join(f"{100 * iou[j][c]:6.2f}" for j in range(3)))
    for k, v in res.items():
        print(f"{k:<24} {v:.4f}")
    if a.compare:
        ours = json.load(open(a.compare))
        bad = []
        for k, v in res.items():
            if abs(ours[k] - v) > 1e-9:
                bad.append(f"{k}: bdc-occ {ours[k]!r}, reference {v!r}")
        per = ours.get("ray_iou_per_class_at_1_2_4m", {})
        for c in range(FREE):
            for j in range(3):
                o, r = per[CLASSES[c]][j], 100 * iou[j][c]
                if (o is None) != bool(np.isnan(r)) or (o is not None and abs(o - r) > 1e-9):
                    bad.append(f"{CLASSES[c]}@{[1, 2, 4][j]}: bdc-occ {o!r}, reference {r!r}")
        if bad:
            print("DIFFERENT from " + a.compare + ":\n  " + "\n  ".join(bad))
            sys.exit(1)
        print(f"agrees with {a.compare} (RayIoU, its three thresholds and all 17 x 3 per-class IoUs within 1e-9)")


if __name__ == "__main__":
    main()
