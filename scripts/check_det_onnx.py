#!/usr/bin/env python3
"""A detector's ONNX export in ONNX Runtime (and OpenVINO, where installed), box for box.

    cargo run --release -- export --run RUN --onnx --data DATA --out det.onnx --check CHECK
    python3 scripts/check_det_onnx.py det.onnx CHECK --config RUN/config.toml

Runs the graph twice on CHECK/input.npy in each runtime (the two runs must agree), saves its six head maps as CHECK/<runtime>/*.npy,
prints each map's largest difference from the training graph's (CHECK/*.npy, relative to the
map's largest value), then has `bdc-occ decode-det` decode both into boxes with the config's
decoding and scale-NMS and check that they are the same boxes (the decoding is not in the
graph: top-k and NMS are data-dependent). Exit status 1 when any runtime's boxes differ.
Needs `pip install onnxruntime numpy` (benchmark and check scripts only; `openvino` optional).
"""
import argparse
import os
import subprocess
import sys

import numpy as np

MAPS = ["reg", "height", "dim", "rot", "vel", "heatmap"]


def run_ort(model, x, threads):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    s = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
    names = [o.name for o in s.get_outputs()]
    runs = [dict(zip(names, s.run(None, {s.get_inputs()[0].name: x}))) for _ in range(2)]
    return f"onnxruntime {ort.__version__}", runs


def run_openvino(model, x, threads):
    import openvino as ov

    core = ov.Core()
    # fp32: the check is of the graph, not of a lower precision.
    c = core.compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": threads})
    runs = []
    for _ in range(2):
        res = c([x])
        # An output may carry several tensor names (the node's and the graph output's).
        runs.append({m: res[o] for o in c.outputs for m in MAPS if m in o.get_names()})
    return f"openvino {ov.__version__}", runs


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model")
    p.add_argument("check", help="the --check folder of `export --onnx`")
    p.add_argument("--config", required=True, help="the detector's config (its decoding)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--bdc-occ", default=None, help="the bdc-occ binary (default: cargo run --release --)")
    p.add_argument("--overwrite", action="store_true", help="replace maps an earlier run saved")
    a = p.parse_args()

    x = np.load(os.path.join(a.check, "input.npy"))
    graph = {m: np.load(os.path.join(a.check, f"{m}.npy")) for m in MAPS}
    runtimes = [("onnxruntime", run_ort)]
    try:
        import openvino  # noqa: F401

        runtimes.append(("openvino", run_openvino))
    except ImportError:
        print("openvino is not installed: ONNX Runtime only")
    cmd = [a.bdc_occ] if a.bdc_occ else ["cargo", "run", "--release", "--quiet", "--"]
    failed = False
    for folder, run in runtimes:
        name, (out, again) = run(a.model, x, a.threads)
        if any(m in out and not np.array_equal(out[m], again[m]) for m in MAPS):
            print(f"{name}: two runs of one session on the same input differ (a runtime race)")
            failed = True
        missing = [m for m in MAPS if m not in out]
        if missing:
            sys.exit(f"{name}: the graph has no output(s) {missing}; is {a.model} a detector's export?")
        dst = os.path.join(a.check, folder)
        os.makedirs(dst, exist_ok=True)
        for m in MAPS:
            path = os.path.join(dst, f"{m}.npy")
            if os.path.exists(path) and not a.overwrite:
                sys.exit(f"{path} exists; pass --overwrite to replace it")
            np.save(path, np.ascontiguousarray(out[m], dtype=np.float32))
        diffs = []
        for m in MAPS:
            g, r = graph[m].astype(np.float64), out[m].astype(np.float64)
            if g.shape != r.shape:
                sys.exit(f"{name}: `{m}` is {r.shape}, the training graph's {g.shape}")
            diffs.append(f"{m} {np.abs(g - r).max() / max(np.abs(g).max(), 1e-6):.2e}")
        print(f"{name}: largest |difference| per map, relative to its largest value: " + ", ".join(diffs))
        r = subprocess.run(cmd + ["decode-det", "--config", a.config, "--maps", dst, "--against", a.check])
        if r.returncode != 0:
            print(f"{name}: the boxes differ from the training graph's")
            failed = True
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
