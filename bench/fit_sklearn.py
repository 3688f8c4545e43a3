#!/usr/bin/env python3
"""Time scikit-learn fits on datasets written by the Rust benchmark.

Usage:
    fit_sklearn.py --data DIR --out FILE.json [--threads N] [--repeats 3] [--dtype float32|float64]

DATA FORMAT (written by the Rust benchmark, or by gen_data.py for testing)
------------------------------------------------------------------------
DIR holds pairs of files NAME.f32 + NAME.json:

    ridge_<rows>.f32 / ridge_<rows>.json   one per dataset size (e.g. ridge_10000, ridge_200000)
    mlp.f32          / mlp.json            the MLP dataset

NAME.json is a sidecar with exactly three integers:

    {"rows": R, "features": F, "outputs": O}

NAME.f32 is raw little-endian IEEE-754 float32, no header, row-major, X first then Y:

    X: R*F floats  (row r = floats r*F .. r*F+F-1)
    Y: R*O floats  (row r = floats R*F + r*O .. R*F + r*O+O-1)

so the file is exactly 4*R*(F+O) bytes (checked). The benchmark expects F=256 for ridge_*
(any O >= 1; O=1 is passed to sklearn as a 1-D target) and F=32, O=2, R=50000 for mlp, but
any shape is accepted and reported.

WHAT IS TIMED (wall clock, time.perf_counter, median of --repeats (default 3), after
--warmup (default 1) untimed fits of the same kind on the same data)
-------------------------------------------------------------------------------------
1. For every ridge_* dataset: Ridge(alpha=1.0, solver="cholesky", fit_intercept=False).fit(X, Y)
   (sklearn solves (X^T X + alpha I) w = X^T Y; with float32 input it stays in float32).
2. On mlp: a fresh MLPRegressor(hidden_layer_sizes=(256,256), activation="relu",
   solver="adam", batch_size=64, learning_rate_init=1e-3, shuffle=True, random_state=rep)
   and ONE call to partial_fit(X, Y), which is exactly one epoch (one shuffled pass over all
   rows in minibatches of 64; sklearn's partial_fit stops after one iteration). The time
   includes weight initialisation and input validation, both negligible against the epoch.
Loading the files is not timed. Arrays are passed to sklearn as C-contiguous float32
(default, matches an f32 Rust fit) or float64 with --dtype float64.

THREADS: before numpy is imported, OMP_NUM_THREADS, OPENBLAS_NUM_THREADS, MKL_NUM_THREADS,
BLIS_NUM_THREADS, VECLIB_MAXIMUM_THREADS and NUMEXPR_NUM_THREADS are set to --threads (default 1,
for comparison with a single-threaded Rust fit), and threadpoolctl also limits the BLAS/OpenMP
pools at run time. The effective pools are reported in the output.

OUTPUT JSON:
    {"sklearn_version", "numpy_version", "python_version", "threads", "thread_env", "dtype",
     "repeats", "warmup", "blas": [...],
     "ridge": [{"rows": N, "features": F, "outputs": O, "seconds": median, "all_seconds": [...]}],
     "mlp_epoch_seconds": median, "mlp_all_seconds": [...], "mlp": {shape + notes}}
"mlp_epoch_seconds" is null when there is no mlp dataset; "ridge" is [] when there are no ridge_*.
"""
import argparse
import json
import os
import re
import sys
import time

THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="directory with ridge_*.f32/.json and mlp.f32/.json")
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads (default 1)")
    p.add_argument("--repeats", type=int, default=3, help="repeats per fit; the median is reported")
    p.add_argument("--warmup", type=int, default=1,
                   help="untimed fits before the timed repeats, per dataset (default 1)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--skip-mlp", action="store_true")
    p.add_argument("--skip-ridge", action="store_true")
    return p.parse_args()


args = parse_args()
if args.threads < 1:
    sys.exit("--threads must be >= 1")
# Must happen before numpy / scipy / sklearn are imported.
for var in THREAD_VARS:
    os.environ[var] = str(args.threads)

import numpy as np  # noqa: E402
import sklearn  # noqa: E402
from sklearn.linear_model import Ridge  # noqa: E402
from sklearn.neural_network import MLPRegressor  # noqa: E402
from threadpoolctl import threadpool_info, threadpool_limits  # noqa: E402


def load(data_dir, name, dtype):
    with open(os.path.join(data_dir, name + ".json")) as f:
        meta = json.load(f)
    rows, feats, outs = int(meta["rows"]), int(meta["features"]), int(meta["outputs"])
    path = os.path.join(data_dir, name + ".f32")
    raw = np.fromfile(path, dtype="<f4")
    want = rows * (feats + outs)
    if raw.size != want:
        sys.exit(f"{path}: {raw.size} floats, sidecar says {rows}*({feats}+{outs}) = {want}")
    x = raw[: rows * feats].reshape(rows, feats)
    y = raw[rows * feats:].reshape(rows, outs)
    x = np.ascontiguousarray(x, dtype=dtype)
    y = np.ascontiguousarray(y, dtype=dtype)
    if outs == 1:
        y = y.ravel()
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        sys.exit(f"{path}: non-finite values")
    return x, y, rows, feats, outs


def timed(fn, repeats):
    for w in range(args.warmup):
        fn(1000 + w)
    times = []
    for rep in range(repeats):
        t0 = time.perf_counter()
        fn(rep)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), times


def main():
    dtype = np.dtype(args.dtype)
    names = sorted(os.listdir(args.data))
    ridge_sets = sorted(
        (int(m.group(1)), m.group(0)[:-4])
        for n in names
        if (m := re.fullmatch(r"ridge_(\d+)\.f32", n))
    )
    result = {
        "sklearn_version": sklearn.__version__,
        "numpy_version": np.__version__,
        "python_version": sys.version.split()[0],
        "threads": args.threads,
        "thread_env": {v: os.environ[v] for v in THREAD_VARS},
        "dtype": args.dtype,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "ridge": [],
        "mlp_epoch_seconds": None,
    }
    print(f"sklearn {sklearn.__version__}, numpy {np.__version__}, dtype {args.dtype}, "
          f"threads {args.threads} (set {', '.join(THREAD_VARS)}={args.threads} "
          f"and threadpoolctl limit), median of {args.repeats} after {args.warmup} untimed warm-up fit(s)")
    with threadpool_limits(limits=args.threads):
        result["blas"] = [
            {k: i.get(k) for k in ("user_api", "internal_api", "num_threads", "version")}
            for i in threadpool_info()
        ]
        if not args.skip_ridge:
            for rows_hint, name in ridge_sets:
                x, y, rows, feats, outs = load(args.data, name, dtype)

                def fit(_rep, x=x, y=y):
                    Ridge(alpha=1.0, solver="cholesky", fit_intercept=False).fit(x, y)

                med, all_t = timed(fit, args.repeats)
                result["ridge"].append({"rows": rows, "features": feats, "outputs": outs,
                                        "seconds": med, "all_seconds": all_t})
                print(f"ridge rows={rows} features={feats} outputs={outs}: {med:.4f} s "
                      f"(all {', '.join(f'{t:.4f}' for t in all_t)})")
                del x, y
        mlp_path = os.path.join(args.data, "mlp.f32")
        if not args.skip_mlp and os.path.exists(mlp_path):
            x, y, rows, feats, outs = load(args.data, "mlp", dtype)
            losses = []

            def epoch(rep):
                m = MLPRegressor(hidden_layer_sizes=(256, 256), activation="relu",
                                 solver="adam", batch_size=64, learning_rate_init=1e-3,
                                 shuffle=True, random_state=rep)
                m.partial_fit(x, y)
                assert m.n_iter_ == 1
                if rep < 1000:  # not a warm-up fit
                    losses.append(float(m.loss_))

            med, all_t = timed(epoch, args.repeats)
            result["mlp_epoch_seconds"] = med
            result["mlp_all_seconds"] = all_t
            result["mlp"] = {
                "rows": rows, "features": feats, "outputs": outs,
                "hidden": [256, 256], "activation": "relu", "solver": "adam",
                "batch_size": 64, "learning_rate_init": 1e-3,
                "method": "one MLPRegressor.partial_fit call = one shuffled epoch, fresh model per repeat",
                "epoch_loss": losses,
            }
            print(f"mlp rows={rows} in={feats} out={outs}: one epoch via partial_fit once: "
                  f"{med:.3f} s (all {', '.join(f'{t:.3f}' for t in all_t)})")
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
