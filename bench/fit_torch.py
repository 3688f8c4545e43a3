#!/usr/bin/env python3
"""Time PyTorch (CPU) on the networks `apprentice bench fit` times, on the same data.

Usage:
    fit_torch.py --data DIR --out FILE.json [--threads 1] [--repeats 3]

DIR is what the Rust benchmark writes (see src/bench/fit.rs):

    mlp.f32 / mlp.json   raw little-endian float32, X (rows x 32) then Y (rows x 2), row-major
    cnn.u8  / cnn.json   uint8 observations, one row of frames x height x width x channels
                         bytes per sample (gymnasium's H x W x C, frames oldest first)
    cnn_y.f32            float32 targets, rows x outputs, row-major

cnn.json: {"rows", "height", "width", "channels", "frames", "conv": [[filters, kernel,
stride], ...], "dense": [...], "outputs", "epochs", "batch_size"}.

WHAT IS TIMED (time.perf_counter, median of --repeats after one untimed warm-up):
1. MLP 32-256-256-2 (ReLU), Adam(lr 1e-3), batch 64, MSE: one shuffled epoch over all rows,
   fresh network per repeat; the tensors are in memory before the clock starts.
2. CNN: the convolutions (valid padding, ReLU) and dense layers of cnn.json, Adam(lr 1e-3),
   batch 64, MSE (1/2 mean squared norm, as apprentice's), `epochs` shuffled epochs. The
   uint8 frames stay uint8 in memory; each minibatch is gathered, converted to float32 / 255
   and permuted to NCHW (frame f channel c becomes input channel f*C + c) inside the loop, as
   apprentice decodes its minibatches. Reported as samples per second (rows x epochs / time).

torch.set_num_threads(--threads) and the usual thread variables are set before torch loads.
"""
import argparse
import json
import os
import sys
import time

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    return p.parse_args()


args = parse_args()
for var in THREAD_VARS:
    os.environ[var] = str(args.threads)

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(args.threads)
torch.set_num_interop_threads(1)


def median(values):
    return float(np.median(values))


def mlp_epoch(data_dir, repeats):
    with open(os.path.join(data_dir, "mlp.json")) as f:
        meta = json.load(f)
    rows, feats, outs = meta["rows"], meta["features"], meta["outputs"]
    raw = np.fromfile(os.path.join(data_dir, "mlp.f32"), dtype="<f4")
    x = torch.from_numpy(raw[: rows * feats].reshape(rows, feats).copy())
    y = torch.from_numpy(raw[rows * feats:].reshape(rows, outs).copy())
    times, cpu = [], []
    for rep in range(repeats + 1):
        torch.manual_seed(rep)
        net = torch.nn.Sequential(
            torch.nn.Linear(feats, 256), torch.nn.ReLU(),
            torch.nn.Linear(256, 256), torch.nn.ReLU(),
            torch.nn.Linear(256, outs))
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        t0, c0 = time.perf_counter(), time.process_time()
        order = torch.randperm(rows)
        for start in range(0, rows, 64):
            idx = order[start:start + 64]
            opt.zero_grad(set_to_none=True)
            loss = 0.5 * ((net(x[idx]) - y[idx]) ** 2).sum(1).mean()
            loss.backward()
            opt.step()
        if rep > 0:  # the first is the warm-up
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {"rows": rows, "seconds": median(times), "all_seconds": times,
            "cpu_seconds": median(cpu)}


def cnn_net(meta):
    layers, channels = [], meta["channels"] * meta["frames"]
    h, w = meta["height"], meta["width"]
    for filters, kernel, stride in meta["conv"]:
        layers += [torch.nn.Conv2d(channels, filters, kernel, stride), torch.nn.ReLU()]
        channels = filters
        h, w = (h - kernel) // stride + 1, (w - kernel) // stride + 1
    layers.append(torch.nn.Flatten())
    width = channels * h * w
    for units in meta["dense"]:
        layers += [torch.nn.Linear(width, units), torch.nn.ReLU()]
        width = units
    layers.append(torch.nn.Linear(width, meta["outputs"]))
    return torch.nn.Sequential(*layers)


def cnn_fit(data_dir, repeats):
    with open(os.path.join(data_dir, "cnn.json")) as f:
        meta = json.load(f)
    rows, outs = meta["rows"], meta["outputs"]
    fr, hh, ww, cc = meta["frames"], meta["height"], meta["width"], meta["channels"]
    pixels = np.fromfile(os.path.join(data_dir, "cnn.u8"), dtype=np.uint8)
    if pixels.size != rows * fr * hh * ww * cc:
        sys.exit("cnn.u8 does not hold rows x frames x height x width x channels bytes")
    x = torch.from_numpy(pixels.reshape(rows, fr, hh, ww, cc).copy())
    y = torch.from_numpy(np.fromfile(os.path.join(data_dir, "cnn_y.f32"), dtype="<f4")
                         .reshape(rows, outs).copy())
    batch, epochs = meta["batch_size"], meta["epochs"]
    times, cpu = [], []
    for rep in range(repeats + 1):
        torch.manual_seed(rep)
        net = cnn_net(meta)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(epochs):
            order = torch.randperm(rows)
            for start in range(0, rows, batch):
                idx = order[start:start + batch]
                xb = x[idx].permute(0, 1, 4, 2, 3).reshape(len(idx), fr * cc, hh, ww)
                xb = xb.to(torch.float32).div_(255.0)
                opt.zero_grad(set_to_none=True)
                loss = 0.5 * ((net(xb) - y[idx]) ** 2).sum(1).mean()
                loss.backward()
                opt.step()
        if rep > 0:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    seconds = median(times)
    return {"rows": rows, "epochs": epochs, "seconds": seconds, "all_seconds": times,
            "cpu_seconds": median(cpu), "samples_per_second": rows * epochs / seconds,
            "samples_per_cpu_second": rows * epochs / median(cpu)}


def main():
    result = {"torch_version": torch.__version__, "threads": torch.get_num_threads(),
              "repeats": args.repeats}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), median of "
          f"{args.repeats} after one untimed warm-up")
    if os.path.exists(os.path.join(args.data, "mlp.f32")):
        result["mlp"] = mlp_epoch(args.data, args.repeats)
        print(f"mlp epoch: {result['mlp']['seconds']:.3f} s ({result['mlp']['cpu_seconds']:.3f} CPU-s)")
    if os.path.exists(os.path.join(args.data, "cnn.u8")):
        result["cnn"] = cnn_fit(args.data, args.repeats)
        print(f"cnn: {result['cnn']['samples_per_second']:.0f} samples/s, "
              f"{result['cnn']['samples_per_cpu_second']:.0f} samples/CPU-s")
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main()
