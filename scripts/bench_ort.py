#!/usr/bin/env python3
"""Times one float convolution in ONNX Runtime, for `bdc-occ bench --ort` (issue 6).

Prints one JSON object: {"ms": median milliseconds, "runs": n, "ort": version}.
onnxruntime and onnx come from PyPI (`pip install onnxruntime onnx`); they are a benchmark
tool, not a dependency of bdc-occ.

    python3 scripts/bench_ort.py --conv 1,128,100,100,128,3,1 --threads 2
"""
import argparse
import json
import statistics
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper


def conv_model(n, c, h, w, co, k, s):
    rng = np.random.default_rng(0)
    weight = rng.standard_normal((co, c, k, k), dtype=np.float32) * 0.05
    bias = rng.standard_normal((co,), dtype=np.float32) * 0.05
    pad = k // 2
    ho = (h + 2 * pad - k) // s + 1
    wo = (w + 2 * pad - k) // s + 1
    node = helper.make_node("Conv", ["x", "w", "b"], ["y0"], kernel_shape=[k, k], strides=[s, s], pads=[pad] * 4)
    relu = helper.make_node("Relu", ["y0"], ["y"])
    graph = helper.make_graph(
        [node, relu],
        "conv",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [n, c, h, w])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, co, ho, wo])],
        [numpy_helper.from_array(weight, "w"), numpy_helper.from_array(bias, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--conv", required=True, help="n,c,h,w,co,k,stride")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--min-seconds", type=float, default=0.3)
    a = ap.parse_args()
    n, c, h, w, co, k, s = (int(v) for v in a.conv.split(","))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = a.threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(conv_model(n, c, h, w, co, k, s), opts, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).standard_normal((n, c, h, w), dtype=np.float32)
    sess.run(None, {"x": x})
    times = []
    start = time.perf_counter()
    while len(times) < 3 or (time.perf_counter() - start < a.min_seconds and len(times) < 50):
        t = time.perf_counter()
        sess.run(None, {"x": x})
        times.append((time.perf_counter() - t) * 1e3)
    print(json.dumps({"ms": statistics.median(times), "runs": len(times), "ort": ort.__version__}))


if __name__ == "__main__":
    main()
