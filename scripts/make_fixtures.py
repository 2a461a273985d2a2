#!/usr/bin/env python3
"""Generate the reference fixtures that ursa's tests compare against.

Run from the repository root:

    python3 -m pip install numpy scipy scikit-learn
    python3 scripts/make_fixtures.py

It writes JSON files under tests/fixtures/ (committed, so the tests need no Python):

- metrics.json: random label pairs with scikit-learn's NMI (arithmetic), FMI and ARI, and
  purity from the contingency matrix;
- agglomerative.json: small Gaussian data sets with SciPy's linkage matrix and
  scikit-learn's AgglomerativeClustering labels for several k, per linkage;
- kmeans.json: blobs with scikit-learn's best inertia (k-means++, n_init=10).

The data are generated from fixed seeds, so rerunning the script reproduces the files.
"""
import json
import pathlib

import numpy as np
import scipy
import sklearn
from scipy.cluster.hierarchy import linkage
from sklearn.cluster import AgglomerativeClustering, KMeans
from sklearn.datasets import make_blobs
from sklearn.metrics import (adjusted_rand_score, fowlkes_mallows_score,
                             normalized_mutual_info_score)
from sklearn.metrics.cluster import contingency_matrix

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures"


def purity(truth, pred):
    c = contingency_matrix(truth, pred)
    return float(c.max(axis=0).sum() / c.sum())


def metrics_cases(rng):
    cases = []
    for n, kt, kp in [(10, 2, 3), (50, 3, 3), (100, 5, 8), (200, 10, 4), (37, 1, 4), (64, 4, 1), (500, 20, 20)]:
        truth = rng.integers(0, kt, n)
        # Half the predictions copy the truth so that scores are away from zero.
        pred = np.where(rng.random(n) < 0.5, truth % kp, rng.integers(0, kp, n))
        cases.append({
            "truth": truth.tolist(), "pred": pred.tolist(),
            "nmi": normalized_mutual_info_score(truth, pred),
            "fmi": fowlkes_mallows_score(truth, pred),
            "ari": adjusted_rand_score(truth, pred),
            "purity": purity(truth, pred),
        })
    return cases


def agglomerative_cases(rng):
    cases = []
    for n, d, centers in [(30, 2, 3), (80, 5, 4), (150, 8, 6), (200, 3, 10)]:
        x, _ = make_blobs(n_samples=n, n_features=d, centers=centers, cluster_std=1.5,
                          random_state=int(rng.integers(1 << 31)))
        x = np.round(x, 6)  # what the JSON holds is exactly what was clustered
        entry = {"x": x.tolist(), "linkages": {}}
        for method in ["ward", "average", "complete", "single"]:
            z = linkage(x, method=method, metric="euclidean")
            labels = {str(k): AgglomerativeClustering(n_clusters=k, linkage=method).fit(x).labels_.tolist()
                      for k in [1, 2, 3, centers, min(n, 2 * centers)]}
            entry["linkages"][method] = {"z": z.tolist(), "labels": labels}
        cases.append(entry)
    return cases


def kmeans_cases():
    cases = []
    for n, d, k, std, seed in [(300, 4, 3, 1.0, 1), (500, 10, 8, 2.0, 2), (600, 16, 20, 3.0, 3)]:
        x, _ = make_blobs(n_samples=n, n_features=d, centers=k, cluster_std=std, random_state=seed)
        x = np.round(x, 6)
        inertia = min(KMeans(k, n_init=10, random_state=s).fit(x).inertia_ for s in range(5))
        cases.append({"x": x.tolist(), "k": k, "sklearn_inertia": float(inertia)})
    return cases


def main():
    rng = np.random.default_rng(20261212)
    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"numpy": np.__version__, "scipy": scipy.__version__, "sklearn": sklearn.__version__}
    for name, cases in [("metrics", metrics_cases(rng)), ("agglomerative", agglomerative_cases(rng)),
                        ("kmeans", kmeans_cases())]:
        (OUT / f"{name}.json").write_text(json.dumps({"generated_by": meta, "cases": cases}))
        print(f"wrote {OUT / name}.json ({len(cases)} cases)")


if __name__ == "__main__":
    main()
