#!/usr/bin/env python3
"""Reference side of `ursa bench clustering`: times scikit-learn KMeans or SciPy ward on a
raw little-endian float64 matrix and prints one JSON line. Labels go to --labels-out.

`--algo kmeans-from --starts FILE` runs scikit-learn's Lloyd once from each of the starting
centres in FILE (raw float64, n_init x k x cols: ursa's k-means++ centres), so that the two
implementations are compared from identical starts."""
import argparse
import json
import time

import numpy as np


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--algo", choices=["kmeans", "kmeans-from", "ward"], required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--rows", type=int, required=True)
    p.add_argument("--cols", type=int, required=True)
    p.add_argument("--k", type=int, required=True)
    p.add_argument("--n-init", type=int, default=10)
    p.add_argument("--labels-out", required=True)
    p.add_argument("--seeds", type=int, default=1, help="K-means runs (random_state 0..seeds-1)")
    p.add_argument("--starts", help="kmeans-from: raw float64 starting centres, n_init x k x cols")
    a = p.parse_args()
    x = np.fromfile(a.data, dtype="<f8").reshape(a.rows, a.cols)
    if a.algo == "kmeans":
        import sklearn
        from sklearn.cluster import KMeans
        times, inertias, iters = [], [], []
        for seed in range(a.seeds):
            t = time.perf_counter()
            km = KMeans(a.k, n_init=a.n_init, random_state=seed).fit(x)
            times.append(time.perf_counter() - t)
            inertias.append(float(km.inertia_))
            iters.append(int(km.n_iter_))
        seconds = float(np.mean(times))
        labels = km.labels_
        out = {"inertia": float(np.mean(inertias)), "n_iter": int(np.median(iters)), "version": sklearn.__version__}
    elif a.algo == "kmeans-from":
        import sklearn
        from sklearn.cluster import KMeans
        starts = np.fromfile(a.starts, dtype="<f8").reshape(-1, a.k, a.cols)
        inertias, iters = [], []
        t = time.perf_counter()
        for c in starts:
            km = KMeans(a.k, init=c, n_init=1, max_iter=300, tol=1e-4).fit(x)
            inertias.append(float(km.inertia_))
            iters.append(int(km.n_iter_))
        seconds = time.perf_counter() - t
        labels = km.labels_
        out = {"inertias": inertias, "n_iter": int(np.median(iters)), "version": sklearn.__version__}
    else:
        import scipy
        from scipy.cluster.hierarchy import fcluster, ward
        t = time.perf_counter()
        labels = fcluster(ward(x), a.k, criterion="maxclust")
        seconds = time.perf_counter() - t
        out = {"version": scipy.__version__}
    np.savetxt(a.labels_out, labels, fmt="%d")
    out["seconds"] = seconds
    print(json.dumps(out))


if __name__ == "__main__":
    main()
