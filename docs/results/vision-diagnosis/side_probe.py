"""Is the button's side decodable from the cached tokens at the episode's first frames?"""

import sys

import numpy as np

from pvi_pipeline.cache.store import CacheStore

cs = CacheStore.open(sys.argv[1])
units = [u.id for u in cs.units()]
parts = [cs.read_unit(u) for u in units]
store = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
fi = store["frame_index"]
ep = store["episode_index"]
env = store["environment_state"]
for fmax in (0, 8, 20, 60):
    sel = np.where(fi <= fmax)[0]
    y = np.sign(env[sel, 0])
    for feat in ("vl_embs", "dinov2", "vjepa2"):
        if feat not in store:
            continue
        X = store[feat][sel].reshape(len(sel), -1).astype(np.float64)
        eps = np.unique(ep[sel])
        rng = np.random.default_rng(0)
        rng.shuffle(eps)
        folds = np.array_split(eps, 5)
        acc = []
        for f in folds:
            te = np.isin(ep[sel], f)
            tr = ~te
            mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-6
            A = (X[tr] - mu) / sd
            B = (X[te] - mu) / sd
            lam = 10.0 * A.shape[1]
            # ridge in the dual (n << d)
            K = A @ A.T
            alpha = np.linalg.solve(K + lam * np.eye(len(K)) * 1e-3, y[tr])
            pred = B @ (A.T @ alpha)
            acc.append(np.mean(np.sign(pred) == y[te]))
        print(
            f"frames <= {fmax:3d} ({len(sel)} samples) {feat:8s} shape {store[feat].shape[1:]}: side accuracy {np.mean(acc):.3f}",
            flush=True,
        )
