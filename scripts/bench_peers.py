#!/usr/bin/env python3
"""FlashOcc's float parts in the float engines a user would deploy instead (issue 11, item 5).

Builds, as ONNX graphs with random weights and BN folded into the convs (what an exporter gives
for inference), the parts of the single-frame FlashOcc network (spec §3.3):

- `resnet50_6x256x704`: the image backbone on six 256×704 cameras, outputs of stages 3 and 4;
- `custom_fpn_6x16x44`: the image neck (laterals, nearest upsample, add, 3×3);
- `standard_layer_conv3x3_128x100x100`: one float 3×3 128→128 conv at 100×100 (+ bias, ReLU),
  the float counterpart of the engine's standard binary layer;
- `flashocc_bev_encoder_neck_head_64x200x200`: CustomResNet (three stages of two BasicBlocks,
  128/256/512 channels), FPN_LSS (×4 bilinear, concat, 3×3 640→512, 3×3 512→512, ×2, 3×3
  512→256, 1×1) and the head (3×3 256→256, then the MLP 256→512→288 per cell as 1×1 convs);

and times each in ONNX Runtime fp32, OpenVINO fp32 and OpenVINO's default precision (bf16 where
the CPU has AMX-BF16 / AVX512-BF16), each with the same thread count. The LSS view transform is
not a standard ONNX op and is left out (the engine's takes ~10 ms of a frame).

Prints a JSON list of records `{name, engine, precision, threads, ms, runs, version}` (median of
the runs after a warm-up). `bdc-occ bench --peers` runs it beside the engine's own numbers.
onnx, onnxruntime and openvino come from PyPI (`pip install onnx onnxruntime openvino`); they
are benchmark tools, not dependencies of bdc-occ.

    python3 scripts/bench_peers.py --threads 2 [--min-seconds 2] [--only resnet]

With `--model M.onnx` it times a whole network written by `bdc-occ export --onnx` instead (the
same weights as our engine's file), fed the `input.npy` of its `--check DIR` when given, and
checks each runtime's logits against that folder's `logits.npy` (our training graph's): the
largest |Δ| relative to the largest logit, and the share of identical argmax labels.

    python3 scripts/bench_peers.py --threads 2 --model model.onnx --check check/
"""
import argparse
import json
import statistics
import sys
import time

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


class Graph:
    """A small ONNX graph builder: convs with folded BN (weights + bias), ReLU, pooling."""

    def __init__(self, seed=0):
        self.nodes, self.inits, self.n = [], [], 0
        self.rng = np.random.default_rng(seed)

    def name(self, p):
        self.n += 1
        return f"{p}{self.n}"

    def const(self, arr, p="c"):
        n = self.name(p)
        self.inits.append(numpy_helper.from_array(arr, n))
        return n

    def op(self, kind, inputs, **attrs):
        out = self.name(kind.lower())
        self.nodes.append(helper.make_node(kind, inputs, [out], **attrs))
        return out

    def conv(self, x, ci, co, k, s=1, relu=True):
        fan = ci * k * k
        w = (self.rng.standard_normal((co, ci, k, k), dtype=np.float32) * np.sqrt(2.0 / fan)).astype(np.float32)
        b = (self.rng.standard_normal((co,), dtype=np.float32) * 0.01).astype(np.float32)
        y = self.op("Conv", [x, self.const(w, "w"), self.const(b, "b")], kernel_shape=[k, k], strides=[s, s], pads=[k // 2] * 4)
        return self.op("Relu", [y]) if relu else y

    def model(self, inputs, outputs):
        g = helper.make_graph(
            self.nodes,
            "g",
            [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs],
            [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["n", "c", "h", "w"]) for n in outputs],
            self.inits,
        )
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        onnx.checker.check_model(m)
        return m.SerializeToString()


def resnet50(n=6, h=256, w=704):
    g = Graph(1)
    x = g.conv("x", 3, 64, 7, 2)
    x = g.op("MaxPool", [x], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])
    ci, outs = 64, []
    for stage, (width, blocks) in enumerate(zip([64, 128, 256, 512], [3, 4, 6, 3])):
        for b in range(blocks):
            s = 2 if (b == 0 and stage > 0) else 1
            co = 4 * width
            y = g.conv(x, ci, width, 1)
            y = g.conv(y, width, width, 3, s)  # pytorch style: stride on the 3×3
            y = g.conv(y, width, co, 1, relu=False)
            idn = g.conv(x, ci, co, 1, s, relu=False) if b == 0 else x
            x = g.op("Relu", [g.op("Add", [y, idn])])
            ci = co
        if stage in (2, 3):
            outs.append(x)
    return g.model([("x", [n, 3, h, w])], outs), {"x": (n, 3, h, w)}


def custom_fpn(n=6, h=16, w=44):
    g = Graph(2)
    l0 = g.conv("c4", 1024, 256, 1, relu=False)
    l1 = g.conv("c5", 2048, 256, 1, relu=False)
    up = g.op("Resize", [l1, "", g.const(np.array([1, 1, 2, 2], dtype=np.float32), "s")], mode="nearest")
    y = g.conv(g.op("Add", [l0, up]), 256, 256, 3, relu=False)
    return g.model([("c4", [n, 1024, h, w]), ("c5", [n, 2048, h // 2, w // 2])], [y]), {
        "c4": (n, 1024, h, w),
        "c5": (n, 2048, h // 2, w // 2),
    }


def bev_encoder_neck_head(c=64, size=200):
    g = Graph(3)
    x, ci, feats = "bev", c, []
    for co in (128, 256, 512):
        for b in range(2):
            s = 2 if b == 0 else 1
            y = g.conv(x, ci, co, 3, s)
            y = g.conv(y, co, co, 3, relu=False)
            idn = g.conv(x, ci, co, 3, s, relu=False) if b == 0 else x
            x = g.op("Relu", [g.op("Add", [y, idn])])
            ci = co
        feats.append(x)
    scale4 = g.const(np.array([1, 1, 4, 4], dtype=np.float32), "s")
    scale2 = g.const(np.array([1, 1, 2, 2], dtype=np.float32), "s")
    up = g.op("Resize", [feats[2], "", scale4], mode="linear", coordinate_transformation_mode="align_corners")
    y = g.op("Concat", [feats[0], up], axis=1)
    y = g.conv(y, 640, 512, 3)
    y = g.conv(y, 512, 512, 3)
    y = g.op("Resize", [y, "", scale2], mode="linear", coordinate_transformation_mode="align_corners")
    y = g.conv(y, 512, 256, 3)
    y = g.conv(y, 256, 256, 1, relu=False)
    y = g.conv(y, 256, 256, 3)  # head final conv (+ ReLU)
    y = g.op("Softplus", [g.conv(y, 256, 512, 1, relu=False)])
    y = g.conv(y, 512, 16 * 18, 1, relu=False)
    return g.model([("bev", [1, c, size, size])], [y]), {"bev": (1, c, size, size)}


def standard_conv():
    """The standard layer's float counterpart: 3×3 128→128 at 100×100 with bias and ReLU."""
    g = Graph(4)
    y = g.conv("x", 128, 128, 3)
    return g.model([("x", [1, 128, 100, 100])], [y]), {"x": (1, 128, 100, 100)}


PARTS = {
    "standard_layer_conv3x3_128x100x100": standard_conv,
    "resnet50_6x256x704": resnet50,
    "custom_fpn_6x16x44": custom_fpn,
    "flashocc_bev_encoder_neck_head_64x200x200": bev_encoder_neck_head,
}


def timed(run, min_seconds):
    run()
    times, start = [], time.perf_counter()
    while len(times) < 3 or (time.perf_counter() - start < min_seconds and len(times) < 50):
        t = time.perf_counter()
        run()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times), len(times)


def ort_runner(model, feeds, threads):
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(model, o, providers=["CPUExecutionProvider"])
    return (lambda: sess.run(None, feeds)), ort.__version__


def ov_runner(model, feeds, threads, precision):
    import openvino as ov

    core = ov.Core()
    cfg = {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1}
    if precision == "f32":
        cfg["INFERENCE_PRECISION_HINT"] = "f32"
    compiled = core.compile_model(core.read_model(model, b""), "CPU", cfg)
    hint = compiled.get_property("INFERENCE_PRECISION_HINT")
    used = hint.get_type_name() if hasattr(hint, "get_type_name") else str(hint)
    req = compiled.create_infer_request()
    return (lambda: req.infer(feeds)), ov.__version__, used


def exported(path, check):
    """A model of `bdc-occ export --onnx`: its bytes, its feeds and our logits (or None)."""
    import os

    with open(path, "rb") as f:
        model = f.read()
    graph = onnx.load_from_string(model).graph
    name = graph.input[0].name
    shape = [d.dim_value for d in graph.input[0].type.tensor_type.shape.dim]
    if check:
        x = np.load(os.path.join(check, "input.npy"))
        ref = np.load(os.path.join(check, "logits.npy"))
        if list(x.shape) != shape:
            sys.exit(f"{check}/input.npy is {list(x.shape)}, the model takes {shape}")
    else:
        x, ref = np.random.default_rng(7).standard_normal(shape, dtype=np.float32), None
    return model, {name: x}, ref


def agreement(out, ref):
    """Largest |Δ| over the largest |logit|, and the share of identical argmax labels."""
    out = np.asarray(out).reshape(ref.shape)
    rel = float(np.abs(out - ref).max() / max(np.abs(ref).max(), 1e-30))
    same = float((out.argmax(-1) == ref.argmax(-1)).mean())
    return rel, same


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--min-seconds", type=float, default=2.0)
    ap.add_argument("--only", default="", help="substring of the parts to run")
    ap.add_argument("--model", help="an exported network (bdc-occ export --onnx) instead of the parts")
    ap.add_argument("--check", help="with --model: the export's --check folder (input.npy, logits.npy)")
    a = ap.parse_args()
    rng = np.random.default_rng(7)
    records = []
    if a.model:
        import os

        model, feeds, ref = exported(a.model, a.check)
        parts = {os.path.basename(a.model): (model, feeds, ref)}
    else:
        parts = {}
        for name, build in PARTS.items():
            if a.only in name:
                model, shapes = build()
                parts[name] = (model, {k: rng.standard_normal(s, dtype=np.float32) for k, s in shapes.items()}, None)
    for name, (model, feeds, ref) in parts.items():
        runners = []
        try:
            run, version = ort_runner(model, feeds, a.threads)
            runners.append(("onnxruntime", "f32", run, version))
        except ImportError as e:
            print(f"skipping ONNX Runtime: {e}", file=sys.stderr)
        try:
            for precision in ("f32", "default"):
                run, version, used = ov_runner(model, feeds, a.threads, precision)
                runners.append(("openvino", f"{used} (default)" if precision == "default" else "f32", run, version))
        except ImportError as e:
            print(f"skipping OpenVINO: {e}", file=sys.stderr)
        for engine, precision, run, version in runners:
            record = {"name": name, "engine": engine, "precision": precision, "threads": a.threads, "version": version}
            if ref is not None:
                out = run()
                out = out[0] if isinstance(out, list) else next(iter(out.values()))
                record["max_rel_diff"], record["argmax_agree"] = agreement(out, ref)
            ms, n = timed(run, a.min_seconds)
            record.update({"ms": ms, "runs": n})
            records.append(record)
            extra = f" (|Δ|/max {record['max_rel_diff']:.1e}, argmax {100 * record['argmax_agree']:.3f} %)" if ref is not None else ""
            print(f"{name} {engine} {precision}: {ms:.1f} ms{extra}", file=sys.stderr)
    print(json.dumps(records))


if __name__ == "__main__":
    main()
