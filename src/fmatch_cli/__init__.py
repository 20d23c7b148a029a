"""fmatch: dense non-rigid 3D shape matching.

Map convention used everywhere: ``p2p_ab`` is an integer array with one entry per
vertex of A giving its matched vertex on B ("A -> B"). ``C_ab`` is the k x k
functional map that transports spectral coefficients of functions on A to B.
"""
import os

# Multi-threaded OpenBLAS makes scipy's eigsh erratic (1 s to 20 s) on small
# machines; one thread is fast and stable. Must be set before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__version__ = "0.5.0"
