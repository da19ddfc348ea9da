"""The peer of `heatcorr match A B --refine zoomout`: pyFM (PyPI `pyfmaps`) from two mesh files,
cold, as its README runs it: area-normalised meshes, 150 Laplace-Beltrami eigenpairs each, WKS
descriptors (100, every fifth kept), the functional map of size 35 fitted with its default
energies, then ZoomOut to 150 in steps of 5, and the point map. Writes the map (for each vertex of
A, its vertex of B) to OUT as text, one index a line.
Usage: python3 eval/perf/pyfm_pair.py A.off B.off OUT [SUBSAMPLE]
(SUBSAMPLE: ZoomOut on that many farthest-point samples, pyFM's own option; default none)."""
import sys

import numpy as np
from pyFM.functional import FunctionalMapping
from pyFM.mesh import TriMesh

a, b, out = sys.argv[1:4]
subsample = int(sys.argv[4]) if len(sys.argv) > 4 else None
# pyFM maps mesh2 -> mesh1 (p2p_21[i] is mesh1's vertex for mesh2's vertex i): B is mesh1, A mesh2
mesh1 = TriMesh.load(b, area_normalize=True, center=False)
mesh2 = TriMesh.load(a, area_normalize=True, center=False)
model = FunctionalMapping(mesh1, mesh2)
model.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=150)
model.fit(K=(35, 35))
fm = model.zoomout_refine(nit=(150 - 35) // 5, step=5, subsample=subsample)
p2p = model.get_p2p(FM=fm, n_jobs=1)
np.savetxt(out, p2p, fmt="%d")
