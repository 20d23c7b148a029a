"""`SpectralShape`: what the spectral stage gives every later stage. Imports no scipy, so
that checking a cache entry (`fmatch preprocess` on a hit) does not."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import scipy.sparse as sp

N_WKS = 128


@dataclass
class SpectralShape:
    """Per-shape operators (n vertices, k eigenpairs); float32 except sparse indices.

    vertices: (n, 3) unit-area, centred coordinates.   faces: (m, 3).
    mass: (n,) lumped mass (sums to 1).                 evals: (k,) >= 0, ascending.
    evecs: (n, k) M-orthonormal eigenfunctions Phi; evecs_trans = Phi^T M is (k, n).
    grad_x, grad_y: (n, n) sparse tangent-gradient operators (DiffusionNet frames).
    stiffness: (n, n) sparse PSD cotangent (or robust) stiffness W.
    wks: (n, 128) wave kernel signature.   centre (3,), scale: x_unit = (x - centre) * scale.
    """

    vertices: np.ndarray
    faces: np.ndarray
    mass: np.ndarray
    evals: np.ndarray
    evecs: np.ndarray
    grad_x: sp.csr_matrix
    grad_y: sp.csr_matrix
    stiffness: sp.csr_matrix
    wks: np.ndarray
    centre: np.ndarray
    scale: float

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    @property
    def evecs_trans(self) -> np.ndarray:
        return (self.evecs * self.mass[:, None]).T

    @property
    def area(self) -> float:
        return float(self.mass.sum())
