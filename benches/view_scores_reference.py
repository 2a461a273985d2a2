"""Reference side of `ursa bench view-scores`: the semantic-view-score loop (cluster each
small problem with ward, score every picture with the local Fowlkes-Mallows index) written
two ways, on the problems ursa wrote:

- scikit-learn: AgglomerativeClustering(ward) on each problem's features, local FM in numpy;
- batched numpy: one squared-distance matrix of all pictures (timed apart, as setup), then
  problems grouped by size and merged together, Lance-Williams ward on (B, n, n) tensors,
  vectorised local FM.

Prints JSON: per implementation the problems, seconds, setup seconds and the sum of local FM
(a checksum to compare with ursa's); writes scikit-learn's partitions for the agreement check.
"""

import argparse
import json
import time

import numpy as np
import sklearn
from sklearn.cluster import AgglomerativeClustering


def local_fm(truth, pred):
    """Local FM of each item (eq. 6.9): 1 when alone in class and cluster, 0 when tp = 0."""
    return local_fm_batch(truth[None], pred[None])[0]


def local_fm_batch(truth, pred):
    same_c = pred[:, :, None] == pred[:, None, :]
    same_t = truth[:, :, None] == truth[:, None, :]
    n = truth.shape[1]
    eye = np.eye(n, dtype=bool)[None]
    same_c &= ~eye
    same_t &= ~eye
    tp = (same_c & same_t).sum(2).astype(float)
    inc = same_c.sum(2).astype(float)
    incl = same_t.sum(2).astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(tp > 0, tp / np.sqrt(inc * incl), 0.0)
    return np.where((inc == 0) & (incl == 0), 1.0, v)


def ward_batch(d, k):
    """Ward on a batch of squared-distance matrices (B, n, n), each cut at its own k."""
    b, n, _ = d.shape
    d = d.astype(np.float64, copy=True)
    rows = np.arange(b)
    d[:, np.arange(n), np.arange(n)] = np.inf
    size = np.ones((b, n))
    label = np.tile(np.arange(n), (b, 1))
    out = label.copy()
    alive = np.ones((b, n), dtype=bool)
    for step in range(n - 1):
        snap = k == n - step
        out[snap] = label[snap]
        flat = d.reshape(b, -1).argmin(1)
        i, j = np.divmod(flat, n)
        i, j = np.minimum(i, j), np.maximum(i, j)
        ni, nj = size[rows, i][:, None], size[rows, j][:, None]
        dij = d[rows, i, j][:, None]
        di, dj = d[rows, i, :], d[rows, j, :]
        with np.errstate(invalid="ignore"):
            new = ((ni + size) * di + (nj + size) * dj - size * dij) / (ni + nj + size)
        new[~alive] = np.inf
        new[rows, i] = np.inf
        new[rows, j] = np.inf
        d[rows, i, :] = new
        d[rows, :, i] = new
        d[rows, j, :] = np.inf
        d[rows, :, j] = np.inf
        size[rows, i] = (ni + nj)[:, 0]
        alive[rows, j] = False
        label = np.where(label == j[:, None], i[:, None], label)
    snap = k == 1
    out[snap] = label[snap]
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--features", required=True)
    p.add_argument("--rows", type=int, required=True)
    p.add_argument("--dim", type=int, required=True)
    p.add_argument("--problems", required=True)
    p.add_argument("--sklearn-problems", type=int, default=2000)
    p.add_argument("--labels-out", required=True)
    a = p.parse_args()
    x = np.fromfile(a.features, dtype="<f4").reshape(a.rows, a.dim)
    problems = []
    with open(a.problems) as f:
        for line in f:
            k, truth, pics = json.loads(line)
            problems.append((k, np.array(truth), np.array(pics)))
    sides = []

    # scikit-learn, problem by problem.
    t = time.perf_counter()
    total = 0.0
    labels = []
    for k, truth, pics in problems[: a.sklearn_problems]:
        if len(pics) <= k:
            pred = np.arange(len(pics))
        else:
            pred = AgglomerativeClustering(n_clusters=k, linkage="ward").fit_predict(x[pics])
        total += local_fm(truth, pred).sum()
        labels.append(pred.tolist())
    sides.append({
        "name": "scikit-learn loop",
        "problems": min(a.sklearn_problems, len(problems)),
        "seconds": time.perf_counter() - t,
        "setup_seconds": 0.0,
        "local_fm_sum": total,
    })
    with open(a.labels_out, "w") as f:
        for l in labels:
            f.write(json.dumps(l) + "\n")

    # Batched numpy: one distance matrix, then problems of one size together.
    t = time.perf_counter()
    x64 = x.astype(np.float64)
    norms = (x64 * x64).sum(1)
    dist = np.maximum(norms[:, None] + norms[None, :] - 2.0 * (x64 @ x64.T), 0.0)
    setup = time.perf_counter() - t
    t = time.perf_counter()
    total = 0.0
    by_size = {}
    for k, truth, pics in problems:
        by_size.setdefault(len(pics), []).append((k, truth, pics))
    for n, group in by_size.items():
        for start in range(0, len(group), 4096):
            chunk = group[start : start + 4096]
            pics = np.stack([g[2] for g in chunk])
            truth = np.stack([g[1] for g in chunk])
            k = np.array([g[0] for g in chunk])
            sub = dist[pics[:, :, None], pics[:, None, :]]
            pred = ward_batch(sub, k)
            total += local_fm_batch(truth, pred).sum()
    sides.append({
        "name": "batched numpy (ward + local FM)",
        "problems": len(problems),
        "seconds": time.perf_counter() - t,
        "setup_seconds": setup,
        "local_fm_sum": total,
    })
    print(json.dumps({
        "sides": sides,
        "versions": {"numpy": np.__version__, "scikit-learn": sklearn.__version__},
    }))


if __name__ == "__main__":
    main()
