"""Measuring predictions: the metrics, the baselines, the evaluation runner, the AMASS protocols.

* ``metrics``: MPJPE, MPJRE, MPJVE, jitter and the per-part errors of one sequence; Markdown tables.
* ``baselines``: pure IK (Final-IK-like), nearest neighbour (CoolMoves-like) and a GRU, with the
  predictor interface of ``runner``.
* ``runner``: ``avatarposer eval``'s core: predictors over clips, per-content and comparison tables.
* ``protocols``: the AvatarPoser paper's AMASS protocols 1 and 2 and its Table 1.
* ``ground_truth``: the calibration estimator run on clean mocap (the true body scale, the training
  body's standing head height).
"""
from .._lazy import lazy_exports

_EXPORTS = {
    "markdown_table": "metrics", "sequence_metrics": "metrics",
    "compare": "runner", "evaluate": "runner", "load_motions": "runner", "motion_files": "runner", "report": "runner",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
