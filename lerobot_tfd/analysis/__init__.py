"""Representation analysis: Grad-CAM maps, t-SNE of task sequences, and the numbers behind them
(CAM mass in the interaction region, before/after separability). `lerobot-tfd-analyze` runs it all."""

from lerobot_tfd.analysis.cam import (
    CAM_TARGETS,
    InputGeometry,
    before_after_direction,
    cam_layer,
    compute_cams,
    embed_frames,
)
from lerobot_tfd.analysis.sources import (
    AnalysisFrames,
    AnalysisInputError,
    fho_frames,
    lerobot_frames,
    simulated_episodes,
)
from lerobot_tfd.analysis.stats import bootstrap_ci, cam_mass, separability

__all__ = [
    "CAM_TARGETS",
    "AnalysisFrames",
    "AnalysisInputError",
    "InputGeometry",
    "before_after_direction",
    "bootstrap_ci",
    "cam_layer",
    "cam_mass",
    "compute_cams",
    "embed_frames",
    "fho_frames",
    "lerobot_frames",
    "separability",
    "simulated_episodes",
]
