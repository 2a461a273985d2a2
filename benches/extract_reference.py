#!/usr/bin/env python3
"""Reference side of `ursa bench extraction`: the same model, preprocessing and batching with
the `onnxruntime` Python package and Pillow, timed end to end (file read and decode to
features). Prints one JSON line; the features go to --features-out (little-endian float32) so
that ursa can check both sides computed the same thing."""
import argparse
import json
import os
import time

import numpy as np
import onnxruntime as ort
from PIL import Image

FILTERS = {"catmull-rom": Image.BICUBIC, "bilinear": Image.BILINEAR, "nearest": Image.NEAREST,
           "lanczos3": Image.LANCZOS}


def preprocess(path, cfg):
    spec = cfg["input"]
    im = Image.open(path).convert("RGB")
    w, h = im.size
    side = max(1, int(min(w, h) * spec["resize"]["crop_fraction"]))
    left, top = (w - side) // 2, (h - side) // 2
    im = im.crop((left, top, left + side, top + side))
    im = im.resize((spec["width"], spec["height"]), FILTERS[spec["resize"]["filter"]])
    x = np.asarray(im, dtype=np.float32)
    if spec["channel_order"] == "bgr":
        x = x[:, :, ::-1]
    x = (x - np.array(spec["mean"], np.float32)) / np.array(spec["std"], np.float32)
    return x.transpose(2, 0, 1) if spec["layout"] == "nchw" else x


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--model-dir", required=True)
    p.add_argument("--files", required=True, help="text file, one image path per line")
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--features-out", required=True)
    a = p.parse_args()
    cfg = json.load(open(os.path.join(a.model_dir, "config.json")))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = a.threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(os.path.join(a.model_dir, cfg.get("file", "model.onnx")), opts,
                                providers=["CPUExecutionProvider"])
    files = [l.strip() for l in open(a.files) if l.strip()]
    run = lambda batch: sess.run([cfg["outputs"]["features"]],
                                 {cfg["input"]["name"]: np.stack([preprocess(f, cfg) for f in batch])})[0]
    run(files[: a.batch])  # warm-up, as on the ursa side
    t = time.perf_counter()
    out = [run(files[i : i + a.batch]) for i in range(0, len(files), a.batch)]
    seconds = time.perf_counter() - t
    np.concatenate(out).astype("<f4").tofile(a.features_out)
    print(json.dumps({"seconds": seconds, "n": len(files), "version": ort.__version__}))


if __name__ == "__main__":
    main()
