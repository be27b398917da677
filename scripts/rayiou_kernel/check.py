#!/usr/bin/env python3
"""Checks scripts/rayiou_reference.py's ray caster against the official CUDA kernel itself.

Usage:  python3 scripts/rayiou_kernel/check.py FLASHOCC_CHECKOUT DATA_DIR PRED_DIR [--samples 3]

The official ray caster (`render_forward_cuda_kernel` of FlashOcc's / SparseOcc's
`lib/dvr/dvr.cu`) is plain C++ inside a `__global__` function. This takes it unchanged from the
given checkout, compiles it for the CPU with `harness.cpp` (a stand-in for the torch tensor
accessors and the CUDA thread indices; needs a C++17 compiler), casts the 14 040 lidar rays from
three origins through the labels and the predictions of a few samples, and compares the
kernel's float32 distances and voxel indices with the NumPy transcription's, ray by ray.
`rayiou_reference.py --compare` then checks bdc-occ's metric against the transcription.
"""
import argparse, os, re, subprocess, sys, tempfile
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import rayiou_reference as R  # noqa: E402


def build(flashocc, tmp):
    src = open(os.path.join(flashocc, "lib", "dvr", "dvr.cu")).read()
    defs = "\n".join(l for l in src.splitlines() if re.match(r"#define (MAX_D|MAX_STEP)\b", l))
    m = re.search(r"template <typename scalar_t>\s*__global__ void render_forward_cuda_kernel\(.*?\n}\n", src, re.S)
    if not m or "MAX_STEP" not in defs:
        sys.exit(f"{flashocc}/lib/dvr/dvr.cu: render_forward_cuda_kernel not found")
    open(os.path.join(tmp, "defs.inc"), "w").write(defs + "\n")
    open(os.path.join(tmp, "kernel.inc"), "w").write(m.group(0))
    exe = os.path.join(tmp, "harness")
    subprocess.run(["c++", "-O2", "-std=c++17", "-I", tmp, "-o", exe, os.path.join(HERE, "harness.cpp")], check=True)
    return exe


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("flashocc")
    ap.add_argument("data")
    ap.add_argument("predictions")
    ap.add_argument("--samples", type=int, default=3)
    a = ap.parse_args()
    lower, voxel = R.dataset_grid(a.data)
    _, t = R.load_tables(a.data)
    scenes = {s["token"]: s["name"] for s in t["scene"]}
    rays = R.generate_lidar_rays()
    with tempfile.TemporaryDirectory() as tmp:
        exe = build(a.flashocc, tmp)
        samples = [s for s in t["sample"] if os.path.exists(os.path.join(a.predictions, s["token"], "pred.npz"))][: a.samples]
        total = differ = 0
        for s in samples:
            gt = np.load(os.path.join(a.data, "gts", scenes[s["scene_token"]], s["token"], "labels.npz"))["semantics"]
            pred = np.load(os.path.join(a.predictions, s["token"], "pred.npz"))["semantics"]
            for sem in (gt, pred):
                for origin in (np.array([0.94, 0.0, 1.84]), np.array([-7.3, 2.1, 1.9]), np.array([12.5, -3.3, 1.7])):
                    d, c = R.render(sem, origin, rays, lower, voxel, raw=True)
                    off = np.asarray(lower, np.float32).astype(np.float64)
                    sc = np.asarray(voxel, np.float32).astype(np.float64)
                    o = ((origin - off) / sc).astype(np.float32)
                    e = ((rays.astype(np.float64) + origin - off) / sc).astype(np.float32)
                    X, Y, Z = sem.shape
                    sigma = (sem != R.FREE).astype(np.int64).transpose(2, 1, 0)  # occ_pred.permute(2, 1, 0)
                    inp = (f"{X} {Y} {Z}\n" + " ".join(map(str, sigma.ravel())) + "\n" + " ".join(repr(float(v)) for v in o)
                           + f"\n{len(e)}\n" + "\n".join(" ".join(repr(float(v)) for v in r) for r in e))
                    out = subprocess.run([exe], input=inp.encode(), capture_output=True, check=True).stdout.decode()
                    k = np.loadtxt(out.splitlines())
                    kd, kc = k[:, 0].astype(np.float32), k[:, 1:].astype(np.int64)
                    total += len(d)
                    differ += int(((kd != d) | np.any(kc != c, axis=1)).sum())
    print(f"{len(samples)} samples x 2 grids x 3 origins: {total} rays, {differ} differ from the official kernel "
          f"(float32 distance or voxel index)")
    sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
