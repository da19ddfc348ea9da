"""A client of the heatcorr HTTP service: dense vertex-to-vertex correspondences between triangle
meshes (FM-Net trained with heat kernels). Needs only numpy and the standard library.

    from heatcorr import Client
    c = Client("http://127.0.0.1:8080")
    m = c.correspond("a.off", "b.off")   # numpy uint32 array: m[i] is b's vertex matched to a's i
"""

from .client import Client, HeatcorrError

__all__ = ["Client", "HeatcorrError"]
__version__ = "0.1.0"
