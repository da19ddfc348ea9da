"""scipy's eigsh (ARPACK, shift-invert with SuperLU) on the matrices `heatcorr preprocess
--export-mm` writes: the peer of `heatcorr bench eigen` on the very same problem.
Usage: python3 eval/perf/scipy_eigsh.py DIR [K] [REPEAT]  (prints one JSON object)
Thread counts come from the environment (OMP_NUM_THREADS / OPENBLAS_NUM_THREADS)."""
import json, os, statistics, sys, time

import numpy as np
import scipy
import scipy.io
import scipy.sparse.linalg as sla

d = sys.argv[1]
k = int(sys.argv[2]) if len(sys.argv) > 2 else 150
repeat = int(sys.argv[3]) if len(sys.argv) > 3 else 5
w = scipy.io.mmread(os.path.join(d, "W.mtx")).tocsc()
m = scipy.io.mmread(os.path.join(d, "M.mtx")).tocsc()
area = m.diagonal().sum()
sigma = -0.01 / area  # heatcorr's shift: -0.01 on a unit-area shape
times = []
for run in range(repeat + 1):
    t = time.perf_counter()
    vals, vecs = sla.eigsh(w, k=k, M=m, sigma=sigma, which="LM")
    if run > 0:
        times.append((time.perf_counter() - t) * 1e3)
order = np.argsort(vals)
vals, vecs = vals[order], vecs[:, order]
r = w @ vecs - (m @ vecs) * vals
res = np.linalg.norm(r, axis=0) / np.linalg.norm(m @ vecs, axis=0) / np.maximum(1.0, vals)
gram = vecs.T @ (m @ vecs)
print(json.dumps({
    "benchmark": "scipy eigsh", "scipy": scipy.__version__, "numpy": np.__version__,
    "vertices": w.shape[0], "k": k, "sigma": sigma, "runs": len(times),
    "threads_env": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")},
    "median_ms": statistics.median(times), "min_ms": min(times), "max_ms": max(times),
    "residual_max": float(res.max()),
    "orthonormality_max": float(np.abs(gram - np.eye(k)).max()),
    "eigenvalues": [float(vals[0]), float(vals[1]), float(vals[-1])],
}, indent=1))
