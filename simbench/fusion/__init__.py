"""Gaussian map fusion: the posterior of each map element given every head's law, earlier frames
carried by the ego's motion, vehicle tracks and the scene's shared rigid error.

Layout (one concept per module):

- `laws`: the value types `BlockLowRank` (Σ = blkdiag(B) + L Lᵀ: det, iid, blockdiag, lrpd) and
  `Dense` (full), one constructor per head, densities with per-point masks;
- `product`: `fuse` (products of Gaussians, O(N·R²) in block-low-rank form), `PointInfo`,
  `condition_points`, `compress_rank`, `observe_linear`;
- `carry`: the rigid ego-motion carry and the re-parametrisation onto a later frame's points;
- `associate`: gated one-to-one matching of carried elements with the current ones;
- `temporal`: the AR(1) correlation of successive frames (exact joint law, ESS inflation);
- `tracks`: vehicle tracks as lateral observations of centerlines;
- `scene`: the coupling of all elements through the shared rigid error;
- `recursive`: `MapFusion`, the frame-by-frame filter for the closed loop;
- `table_data`, `table_stats`, `table`: Table V ("what fusion buys") on generated keyframes.
"""

from simbench.fusion.associate import associate
from simbench.fusion.carry import carry
from simbench.fusion.laws import (
    BlockLowRank,
    Dense,
    Gaussian,
    blockdiag_law,
    covariance,
    det_law,
    full_law,
    iid_law,
    law_from_distribution,
    law_from_marginals,
    log_prob,
    lrpd_law,
    mahalanobis_sq,
    marginals,
    to_dense,
)
from simbench.fusion.product import (
    PointInfo,
    compress_rank,
    condition_points,
    fuse,
    observe_linear,
    observe_points,
    to_block_low_rank,
)
from simbench.fusion.recursive import FusionConfig, MapFusion
from simbench.fusion.scene import fuse_scene_rigid
from simbench.fusion.temporal import ar1_joint_covariance, ess_factor, stacked_posterior
from simbench.fusion.tracks import TrackConfig, track_information

__all__ = [
    "BlockLowRank",
    "Dense",
    "FusionConfig",
    "Gaussian",
    "MapFusion",
    "PointInfo",
    "TrackConfig",
    "ar1_joint_covariance",
    "associate",
    "blockdiag_law",
    "carry",
    "compress_rank",
    "condition_points",
    "covariance",
    "det_law",
    "ess_factor",
    "full_law",
    "fuse",
    "fuse_scene_rigid",
    "iid_law",
    "law_from_distribution",
    "law_from_marginals",
    "log_prob",
    "lrpd_law",
    "mahalanobis_sq",
    "marginals",
    "observe_linear",
    "observe_points",
    "stacked_posterior",
    "to_block_low_rank",
    "to_dense",
    "track_information",
]
