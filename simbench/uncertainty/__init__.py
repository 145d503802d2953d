"""Uncertainty heads: distribution families over one flattened polyline (x1, y1, …, xN, yN).

=============  =====================================  =====================
name           covariance of one element              class
=============  =====================================  =====================
det            none (negative L1 as log_prob)         `Deterministic`
iid-laplace    independent Laplace scale b            `IIDLaplace`
iid-gauss      diag(D)                                `IIDGauss`
blockdiag      2×2 per point, Cholesky T              `BlockDiagGauss`
lrpd           diag(D) + κ·L·Lᵀ, L (2N × R)           `LRPDGauss`
full           S·Sᵀ, S dense lower Cholesky           `FullGauss`
=============  =====================================  =====================

All share the `PolylineDistribution` interface and are registered in `HEADS` by name.
"""

from simbench.uncertainty.base import PolylineDistribution, UnsupportedByHeadError
from simbench.uncertainty.blockdiag import BlockDiagGauss
from simbench.uncertainty.det import Deterministic
from simbench.uncertainty.full import FullGauss
from simbench.uncertainty.gauss import IIDGauss
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.laplace import IIDLaplace
from simbench.uncertainty.lrpd import LRPDGauss
from simbench.uncertainty.transforms import SCALE_FLOOR, VAR_FLOOR
from simbench.uncertainty.woodbury import lrpd_log_det_and_inv_quad

__all__ = [
    "HEADS",
    "SCALE_FLOOR",
    "VAR_FLOOR",
    "BlockDiagGauss",
    "Deterministic",
    "FullGauss",
    "IIDGauss",
    "IIDLaplace",
    "LRPDGauss",
    "PolylineDistribution",
    "UnsupportedByHeadError",
    "lrpd_log_det_and_inv_quad",
]
