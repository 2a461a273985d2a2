#!/usr/bin/env python3
"""An independent numpy JULE, to cross-check ursa's (`src/cluster/jule.rs`) on the same
features: JULE.torch's scheme (train.lua, TripletEmbedding.lua) over an MLP d-160-160 with a
hand-written backward pass, and the graph-degree-linkage merging rule (eq. 4.5-4.6) recomputed
per merge. Written from the paper and JULE.torch, not from ursa's code. Its defaults are
ursa's (undamped momentum 0.9, weight decay 5e-5, JULE.torch's learning-rate decay, in-batch
triplets with up to 20 negatives per pair, gamma 2, margin 0.2) but for one: its Xavier
initialisation is the uniform form Glorot and Bengio define, where ursa draws the normal
form of the same variance that the thesis' text describes (`--init xavier-normal` is
ursa's; `--init normal` is JULE.torch's N(0, 0.01)). The README compares the two.

Features are little-endian float32 rows (`benches/extract_reference.py --features-out`, or
ursa's cached features), labels one integer per line. Example, UMist (README, deep clustering):

    python3 benches/jule_reference.py --features f0.bin --features f1.bin --labels \
        ../shared/datasets/umist/true_labels.txt --k 20 --eta 0.2 --seeds 5

Prints one line per run and the mean per features file. Not part of the product; numpy is
single-threaded enough here that OPENBLAS_NUM_THREADS=1 is fastest on 2 cores."""
import argparse
import sys
import time

import numpy as np
from sklearn.metrics import normalized_mutual_info_score as nmi


def knn_graph(X, k):
    sq = (X * X).sum(1)
    D = sq[:, None] + sq[None, :] - 2 * X @ X.T
    np.maximum(D, 0, out=D)
    np.fill_diagonal(D, np.inf)
    idx = np.argsort(D, axis=1, kind="stable")[:, :k]
    d = np.take_along_axis(D, idx, 1)
    return idx, d


def weights(idx, d, n):
    s2 = d.mean()
    W = np.zeros((n, n))
    rows = np.repeat(np.arange(n), idx.shape[1])
    W[rows, idx.ravel()] = np.exp(-d.ravel() / s2)
    return W


def init_clusters(idx, n):
    parent = list(range(n))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        a, b = root(i), root(idx[i, 0])
        if a != b:
            parent[max(a, b)] = min(a, b)
    roots = [root(i) for i in range(n)]
    return relabel(np.array(roots))


def relabel(labels):
    _, first = np.unique(labels, return_index=True)
    order = {labels[i]: r for r, i in enumerate(sorted(first))}
    return np.array([order[l] for l in labels])


def gdl_merge(W, labels, target):
    """Merge the pair of highest affinity (eq. 4.6) until `target` clusters remain. When no
    two clusters are linked any more ursa merges by centroids; here the first such pair
    merges."""
    n = W.shape[0]
    K = labels.max() + 1
    C = np.zeros((n, K))  # membership, one column per cluster (emptied when merged away)
    C[np.arange(n), labels] = 1
    IN = C.T @ W  # IN[a, j] = sum_{i in a} W(i, j)
    OUT = (W @ C).T  # OUT[a, j] = sum_{i in a} W(j, i)
    P = IN * OUT
    M = P @ C  # M[a, b] = sum_{j in b} in_a(j) out_a(j)
    size = C.sum(0)
    A = M / size[:, None] ** 2
    A = A + A.T
    np.fill_diagonal(A, -np.inf)
    for _ in range(K - target):
        a, b = sorted(divmod(np.argmax(A), K))
        C[:, a] += C[:, b]
        C[:, b] = 0
        IN[a] += IN[b]
        OUT[a] += OUT[b]
        IN[b] = OUT[b] = P[b] = 0
        P[a] = IN[a] * OUT[a]
        size[a] += size[b]
        size[b] = 0
        # Only the affinities of the merged cluster change: M[a, c] and M[c, a] for every c.
        M[a] = P[a] @ C
        M[:, a] = P[:, C[:, a] > 0].sum(1)
        M[b] = M[:, b] = 0
        with np.errstate(divide="ignore", invalid="ignore"):
            row = M[a] / size[a] ** 2 + M[:, a] / np.where(size > 0, size, 1) ** 2
        row[size == 0] = -np.inf
        row[a] = -np.inf
        A[a] = A[:, a] = row
        A[b] = A[:, b] = -np.inf
    return relabel(C.argmax(1))


def gdl(X, k, ks=20):
    idx, d = knn_graph(X, ks)
    W = weights(idx, d, X.shape[0])
    return gdl_merge(W, init_clusters(idx, X.shape[0]), k)


class MLP:
    def __init__(self, d, rng, init="xavier"):
        dims = [d, 160, 160]
        self.W, self.b = [], []
        for i, o in zip(dims[:-1], dims[1:]):
            if init == "xavier":
                lim = np.sqrt(6.0 / (i + o))
                self.W.append(rng.uniform(-lim, lim, (i, o)))
            elif init == "xavier-normal":
                self.W.append(rng.normal(0, np.sqrt(2.0 / (i + o)), (i, o)))
            else:
                self.W.append(rng.normal(0, 0.01, (i, o)))
            self.b.append(np.zeros(o))
        self.params = self.W + self.b
        self.vel = [np.zeros_like(p) for p in self.params]

    def forward(self, x):
        h1 = x @ self.W[0] + self.b[0]
        a1 = np.maximum(h1, 0)
        h2 = a1 @ self.W[1] + self.b[1]
        nrm = np.linalg.norm(h2, axis=1, keepdims=True) + 1e-12
        z = h2 / nrm
        return z, (x, h1, a1, nrm, z)

    def backward(self, cache, dz):
        x, h1, a1, nrm, z = cache
        dh2 = (dz - z * (z * dz).sum(1, keepdims=True)) / nrm
        gW1 = a1.T @ dh2
        gb1 = dh2.sum(0)
        da1 = dh2 @ self.W[1].T
        dh1 = da1 * (h1 > 0)
        gW0 = x.T @ dh1
        gb0 = dh1.sum(0)
        return [gW0, gW1, gb0, gb1]

    def step(self, grads, lr, mom=0.9, wd=5e-5, damped=False):
        for p, g, v in zip(self.params, grads, self.vel):
            g = g + wd * p
            v *= mom
            v += (1 - mom) * g if damped else g  # torch7's optim.sgd damps, PyTorch does not
            p -= lr * v


def triplets(labels_b, rng, per=20):
    """In-batch triplets as JULE.torch's organize_samples."""
    uniq = np.unique(labels_b)
    if len(uniq) < 2:
        return None
    nneg = min(per, len(uniq) - 1)
    A, P, N = [], [], []
    for c in uniq:
        mem = np.where(labels_b == c)[0]
        if len(mem) < 2:
            continue
        cand = np.where(labels_b != c)[0]
        take = min(nneg, len(cand))
        ii, jj = np.triu_indices(len(mem), 1)
        npair = len(ii)
        keys = rng.random((npair, len(cand)))
        sel = np.argpartition(keys, take - 1, axis=1)[:, :take] if take < len(cand) else \
            np.tile(np.arange(len(cand)), (npair, 1))
        A.append(np.repeat(mem[ii], take))
        P.append(np.repeat(mem[jj], take))
        N.append(cand[sel].ravel())
    if not A:
        return None
    return np.concatenate(A), np.concatenate(P), np.concatenate(N)


def jule(X, k, seed, eta=0.9, epochs=20, batch=100, lr0=0.01, gamma=2.0, margin=0.2,
         damped=False, init="xavier", inputs="scaled", ks=20, log=None, order_kind="shuffle", per=20):
    rng = np.random.default_rng(seed)
    n, d = X.shape
    U = X / np.linalg.norm(X, axis=1, keepdims=True)
    if inputs == "scaled":
        Xin = U * np.sqrt(d)
    elif inputs == "unit":
        Xin = U
    else:
        Xin = X
    net = MLP(d, rng, init)
    idx, _ = knn_graph(U, ks)
    labels = init_clusters(idx, n)
    K = labels.max() + 1
    step = 0
    t_train = 0.0
    while K > k:
        t = time.perf_counter()
        losses = []
        for _ in range(epochs):
            order = rng.permutation(n) if order_kind == "shuffle" else np.arange(n)
            for s in range(0, n, batch):
                rows = order[s:s + batch]
                tr = triplets(labels[rows], rng, per)
                lr = lr0 * (1 + 1e-4 * step) ** -0.75
                step += 1
                if tr is None:
                    continue
                a, p, q = tr
                z, cache = net.forward(Xin[rows])
                dp = ((z[a] - z[p]) ** 2).sum(1)
                dn = ((z[a] - z[q]) ** 2).sum(1)
                li = gamma * dp - dn + margin
                act = li > 0
                T = len(a)
                losses.append(np.maximum(li, 0).mean())
                # d loss / d z as one b x b coefficient matrix G, dz = G z (the gradient of
                # JULE.torch's criterion, 2/T per active triplet); np.add.at was far slower.
                w = act * (2.0 / T)
                nb = len(rows)
                ia, ip, iq = a * nb, p * nb, q * nb
                flat = np.concatenate([ia + a, ia + p, ia + q, ip + a, ip + p, iq + a, iq + q])
                vals = np.concatenate([w * (gamma - 1), -w * gamma, w, -w * gamma, w * gamma, w, -w])
                G = np.bincount(flat, vals, nb * nb).reshape(nb, nb)
                dz = G @ z
                net.step(net.backward(cache, dz), lr, damped=damped)
        t_train += time.perf_counter() - t
        Z, _ = net.forward(Xin)
        target = max(K - int(np.ceil(eta * K - 1e-9)), k)
        gi, gd = knn_graph(Z, ks)
        W = weights(gi, gd, n)
        labels = gdl_merge(W, labels, target)
        if log:
            log(f"  K {K} -> {labels.max() + 1}, loss {np.mean(losses) if losses else 0:.4f}")
        K = labels.max() + 1
    return labels, t_train


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--features", action="append", required=True,
                    help="float32 rows, one file per model (repeat)")
    ap.add_argument("--dim", type=int, default=1280)
    ap.add_argument("--labels", required=True)
    ap.add_argument("--k", type=int, required=True)
    ap.add_argument("--eta", type=float, default=0.9)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--gdl", action="store_true", help="the merging rule alone")
    ap.add_argument("--damped", action="store_true", help="torch7's damped momentum")
    ap.add_argument("--inputs", default="scaled", choices=["scaled", "unit", "raw"])
    ap.add_argument("--init", default="xavier", choices=["xavier", "xavier-normal", "normal"],
                    help="Glorot uniform, Glorot normal, or JULE.torch's N(0, 0.01)")
    ap.add_argument("--gamma", type=float, default=2.0)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--per", type=int, default=20, help="negatives per positive pair")
    ap.add_argument("--order", default="shuffle", choices=["shuffle", "sequential"])
    ap.add_argument("-v", action="store_true", help="each period on stderr")
    a = ap.parse_args()
    y = np.loadtxt(a.labels).astype(int)
    for path in a.features:
        X = np.fromfile(path, "<f4").reshape(-1, a.dim).astype(np.float64)
        if a.gdl:
            U = X / np.linalg.norm(X, axis=1, keepdims=True)
            print(f"{path} gdl unit rows {nmi(y, gdl(U, a.k)):.3f}, raw {nmi(y, gdl(X, a.k)):.3f}",
                  flush=True)
            continue
        res = []
        for s in range(a.first_seed, a.first_seed + a.seeds):
            t = time.perf_counter()
            l, tt = jule(X, a.k, s, eta=a.eta, epochs=a.epochs, lr0=a.lr, gamma=a.gamma,
                         damped=a.damped, init=a.init, inputs=a.inputs, order_kind=a.order,
                         per=a.per, log=(lambda x: print(x, file=sys.stderr)) if a.v else None)
            res.append(nmi(y, l))
            print(f"{path} seed {s} NMI {res[-1]:.3f} ({time.perf_counter() - t:.1f} s, "
                  f"training {tt:.1f} s)", flush=True)
        sd = np.std(res, ddof=1) if len(res) > 1 else 0.0
        print(f"{path} mean NMI {np.mean(res):.3f} sd {sd:.3f} over {len(res)} seeds", flush=True)


if __name__ == "__main__":
    main()
