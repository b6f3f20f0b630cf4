"""``avatarposer eval``: accuracy (and optionally physical plausibility) of predicted motion.

For every ground-truth motion: tracker signals of its head and wrists
(``TrackerSignals.from_motion``) -> a predictor, run causally -> a predicted
Motion -> :mod:`avatarposer.evaluate.metrics` against the ground truth. Motions are
resampled to 60 fps first, the rate the metrics and models assume. Frame 0 has
no previous tracker frame (no velocity features), so, as in the reference
protocol, frames 1..T-1 are scored. Every summary (overall and per content,
:func:`avatarposer.data.dataset.clip_content` of the file name) is the mean over
sequences, each sequence weighted equally (:func:`avatarposer.evaluate.metrics.aggregate`).

A predictor is anything with ``predict_motion(signals, rest_joints, ik) -> Motion``
returning one pose per signal frame: :class:`avatarposer.learn.predictor.Predictor` or a
baseline of :mod:`avatarposer.evaluate.baselines`. Physical plausibility and the clean-up
come from the caller as functions (``plausibility``, :class:`CleanedPredictor`), so
this module never imports ``sim_eval``; ``avatarposer eval --physics --clean``
(``avatarposer/cli/eval.py``) passes ``sim_eval``'s.

Examples::

    avatarposer eval --checkpoint default --data /data/bandai60 --json results.json
    avatarposer eval --checkpoint default --data /data/bandai60 --split test_seen
    avatarposer eval --checkpoint a.pt b.pt --data clip1.npz clip2.npz --ik none
    avatarposer eval --checkpoint default --data /data/bandai60 --physics --clean
    avatarposer eval --checkpoint default --data /data/bandai60 --physics --track --max-sequences 10
    avatarposer eval --baselines pure-ik knn gru --train-data /data/bandai60 --data /data/bandai60
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from ..data.dataset import clip_content, read_dataset_list
from ..data.motion import DEFAULT_FPS, Motion
from ..errors import AvatarPoserError
from ..geometry.ik import IK_METHODS
from ..headset.features import TrackerSignals
from .metrics import JERK_UNIT, aggregate, jitter, markdown_table, sequence_metrics

BASELINES = ("pure-ik", "knn", "gru")
_SPLIT_LISTS = ("train", "test", "test_seen")  # the lists ``avatarposer data build`` writes
# Plausibility columns shown in the table (all of the plausibility function's scalars go to the JSON).
PHYSICS_COLUMNS: tuple[str, ...] = ("foot_skate_speed_cm_s", "foot_skate_ratio", "penetration_mean_cm",
                                    "floating_mean_cm", "self_contact_ratio", "residual_force_bw")
# Trackability columns (``avatarposer eval --physics --track``: sim_eval.tracking.TrackingResult.trackability, whose
# means over clips are the success rate, the mean time to a fall of the clips that fell, the tracked MPJPE).
TRACK_COLUMNS: tuple[str, ...] = ("track_success", "track_fell", "track_fall_seconds", "track_seconds",
                                  "track_mpjpe_cm")
GROUND_TRUTH = "Ground truth"
FIRST_SCORED_FRAME = 1  # frame 0 has no tracker velocities; models repeat frame 1 there


class MotionPredictor(Protocol):
    def predict_motion(self, signals: TrackerSignals, rest_joints: np.ndarray, ik: str = "fast") -> Motion:
        """T tracker frames -> T-frame full-body Motion, causally."""


# A scored motion -> extra metrics (e.g. sim_eval.metrics.plausibility_metrics: keys PHYSICS_COLUMNS and more).
Plausibility = Callable[[Motion], dict[str, float]]


@dataclasses.dataclass
class SequenceResult:
    """One predicted sequence: its name, metrics and prediction."""

    name: str
    metrics: dict[str, float]
    prediction: Motion


# ---------------------------------------------------------------- data ---

def motion_files(data: list[str | Path], split: str = "test") -> list[Path]:
    """Motion ``.npz`` paths from dataset folders, folders of motions, or files.

    A folder with ``<split>.txt`` (a processed dataset) gives the paths it lists,
    relative to the folder; any other folder gives its ``*.npz`` files, sorted.
    A dataset folder (one with ``manifest.json`` or a split list) without ``<split>.txt`` is an error.
    """
    files: list[Path] = []
    for item in map(Path, data):
        if item.is_dir():
            listing = item / f"{split}.txt"
            splits = sorted(p.stem for p in item.glob("*.txt") if p.stem in _SPLIT_LISTS)
            if listing.is_file():
                files += read_dataset_list(item, split)  # DatasetError for a list that is not UTF-8 or leaves the folder
            elif splits or (item / "manifest.json").is_file():
                raise FileNotFoundError(f"{item}: a dataset folder without {split}.txt; its splits: "
                                        f"{', '.join(splits) or 'none'}")
            else:
                found = sorted(item.glob("*.npz"))
                if not found:
                    raise FileNotFoundError(f"{item}: neither a dataset folder ({split}.txt) nor a folder of motion .npz files")
                files += found
        elif item.is_file():
            files.append(item)
        else:
            raise FileNotFoundError(f"{item}: no such file or folder")
    if not files:
        raise AvatarPoserError(f"no motion files in {', '.join(map(str, data))}")
    stems = [f.stem for f in files]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise AvatarPoserError(f"several motion files share the names {dup[:5]}; predictions are saved by file name")
    return files


def load_motions(files: list[Path], fps: float = DEFAULT_FPS) -> list[tuple[str, Motion]]:
    """(name, motion) pairs, each resampled to ``fps``; the name is the file stem."""
    return [(f.stem, Motion.load(f).resample(fps)) for f in files]


def evenly_spaced(items: list, count: int | None) -> list:
    """At most ``count`` items, evenly spaced, first and last included (all of them for None)."""
    if count is None or count >= len(items):
        return items
    return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]


# ---------------------------------------------------------- evaluation ---

def evaluate(predictor: MotionPredictor, motions: list[tuple[str, Motion]], num_inputs: int = 3, ik: str = "fast",
             plausibility: Plausibility | None = None) -> list[SequenceResult]:
    """Predict every motion from its own trackers and score it.

    Args:
        predictor: see the module docstring.
        motions: (name, ground-truth motion) pairs.
        num_inputs: 3 trackers (head, wrists) or 4 (+pelvis).
        ik: arm refinement passed to the predictor.
        plausibility: when given, its metrics of each scored prediction are added
            (``avatarposer eval --physics``: :func:`sim_eval.metrics.plausibility_metrics`).

    Returns:
        One result per motion; metrics include ``ms_per_frame`` (prediction wall time).
    """
    results = []
    for name, gt in motions:
        signals = TrackerSignals.from_motion(gt, num_inputs)
        start = time.perf_counter()
        pred = predictor.predict_motion(signals, gt.rest_joints, ik=ik)
        elapsed = time.perf_counter() - start
        if pred.num_frames != gt.num_frames:
            raise AvatarPoserError(f"{name}: the predictor returned {pred.num_frames} frames for {gt.num_frames} "
                                   "tracker frames")
        scored = pred.slice(FIRST_SCORED_FRAME, pred.num_frames)
        row = sequence_metrics(scored, gt.slice(FIRST_SCORED_FRAME, gt.num_frames))
        row["ms_per_frame"] = 1000.0 * elapsed / gt.num_frames
        if plausibility is not None:
            row.update(plausibility(scored))
        results.append(SequenceResult(name, row, pred))
    return results


def ground_truth_rows(motions: list[tuple[str, Motion]], plausibility: Plausibility | None = None
                      ) -> list[dict[str, float]]:
    """Per-sequence rows of the ground truth itself (scored frames, as the predictions'): its jitter and,
    with ``plausibility``, its metrics."""
    rows = []
    for _, gt in motions:
        scored = gt.slice(FIRST_SCORED_FRAME, gt.num_frames)
        row = {"jitter": jitter(scored.forward_kinematics()[0], gt.fps) / JERK_UNIT}
        if plausibility is not None:
            row.update(plausibility(scored))
        rows.append(row)
    return rows


def ground_truth_row(motions: list[tuple[str, Motion]], plausibility: Plausibility | None = None) -> dict[str, float]:
    """Table row of the ground truth itself: :func:`aggregate` of :func:`ground_truth_rows`."""
    return aggregate(ground_truth_rows(motions, plausibility))


def compare(predictors: dict[str, MotionPredictor], motions: list[tuple[str, Motion]], num_inputs: int = 3,
            ik: str = "fast", plausibility: Plausibility | None = None) -> dict[str, list[SequenceResult]]:
    """:func:`evaluate` for several predictors on the same motions; name -> results.

    Use :func:`avatarposer.evaluate.metrics.aggregate` on each and :func:`avatarposer.evaluate.metrics.markdown_table` for a side-by-side table.
    """
    return {name: evaluate(p, motions, num_inputs, ik, plausibility) for name, p in predictors.items()}


def ik_comparison(predictor: MotionPredictor, motions: list[tuple[str, Motion]], num_inputs: int = 3,
                  methods: tuple[str, ...] = IK_METHODS, done: dict[str, list[SequenceResult]] | None = None
                  ) -> dict[str, dict[str, float]]:
    """Summaries of one predictor with each arm-IK method: ``'ik=<method>'`` -> metrics incl. ``ms_per_frame``.

    ``done`` maps methods already evaluated on ``motions`` to their results, which are reused.
    """
    done = done or {}
    return {f"ik={m}": aggregate([r.metrics for r in done.get(m) or evaluate(predictor, motions, num_inputs, m)])
            for m in methods}


class CleanedPredictor:
    """A predictor whose motions go through ``clean(motion, signals) -> Motion``
    (``avatarposer eval --clean``: :func:`sim_eval.clean.clean_motion`).

    The tracker signals the predictor got are the clean-up's constraints; ``ms_per_frame`` then
    includes the clean-up.
    """

    def __init__(self, predictor: MotionPredictor, clean: Callable[[Motion, TrackerSignals], Motion]):
        self.predictor = predictor
        self._clean = clean

    def predict_motion(self, signals: TrackerSignals, rest_joints: np.ndarray, ik: str = "fast") -> Motion:
        return self._clean(self.predictor.predict_motion(signals, rest_joints, ik=ik), signals)


def fit_baselines(names: list[str], train: list[Motion], gru_minutes: float = 10.0, load_gru: Path | None = None,
                  save_gru: Path | None = None, gru_steps: int | None = None) -> dict[str, MotionPredictor]:
    """Baselines of :mod:`avatarposer.evaluate.baselines` fitted on ``train``; keys are table names.

    The GRU trains for ``gru_steps`` optimisation steps when given, else for ``gru_minutes`` of wall
    time (:meth:`~avatarposer.evaluate.baselines.GRUBaseline.fit`), unless ``load_gru`` names a file saved
    before; ``save_gru`` keeps it.
    """
    from . import baselines

    out: dict[str, MotionPredictor] = {}
    for name in names:
        if name == "pure-ik":
            out["Pure IK"] = baselines.PureIK().fit(train)
        elif name == "knn":
            out["Nearest neighbour"] = baselines.NearestNeighbour().fit(train)
        elif name == "gru":
            gru = (baselines.GRUBaseline.load(load_gru) if load_gru
                   else baselines.GRUBaseline().fit(train, minutes=gru_minutes, steps=gru_steps))
            if save_gru is not None:
                gru.save(save_gru)
            out["GRU"] = gru
        else:
            raise AvatarPoserError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}")
    return out


# --------------------------------------------------------------- output ---

def report(results: dict[str, list[SequenceResult]], gt_row: dict[str, float] | None = None,
           physics: bool = False, track: bool = False) -> tuple[dict[str, dict[str, float]], str]:
    """Summary rows (method -> metrics, plus the ground-truth row if given) and their Markdown table
    (with ``PHYSICS_COLUMNS`` if ``physics``, ``TRACK_COLUMNS`` if ``track``)."""
    rows = {name: aggregate([r.metrics for r in res]) for name, res in results.items()}
    if gt_row is not None:
        rows[GROUND_TRUTH] = gt_row
    extra = ("ms_per_frame",) + (PHYSICS_COLUMNS if physics else ()) + (TRACK_COLUMNS if track else ())
    return rows, markdown_table(rows, extra)


def tracking_report(results: dict[str, list[SequenceResult]], gt_rows: list[dict[str, float]] | None = None
                    ) -> tuple[dict[str, dict[str, float]], str]:
    """Per-clip trackability (``avatarposer eval --track``): rows ``'<clip> (<method>)'`` with the
    ``TRACK_COLUMNS`` of every method's prediction, and of the ground truth beside them when
    ``gt_rows`` (:func:`ground_truth_rows`, in the order of the results) is given; their Markdown table."""
    rows: dict[str, dict[str, float]] = {}
    names = [r.name for r in next(iter(results.values()))] if results else []
    for i, clip in enumerate(names):
        for method, res in results.items():
            rows[f"{clip} ({method})"] = {k: res[i].metrics[k] for k in TRACK_COLUMNS if k in res[i].metrics}
        if gt_rows is not None:
            rows[f"{clip} ({GROUND_TRUTH.lower()})"] = {k: gt_rows[i][k] for k in TRACK_COLUMNS if k in gt_rows[i]}
    text = "\nTrackability per clip:\n\n" + _columns_table(rows, TRACK_COLUMNS, "Clip") if rows else ""
    return rows, text


def _columns_table(rows: dict[str, dict[str, float]], columns: tuple[str, ...], first: str) -> str:
    """A Markdown table of ``columns`` only, one row per key of ``rows`` (missing or NaN: ``-``)."""
    def cell(v):
        return "-" if v is None or not np.isfinite(v) else f"{v:.2f}"

    lines = [f"| {first} | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 1)]
    lines += [f"| {name} | " + " | ".join(cell(row.get(c)) for c in columns) + " |" for name, row in rows.items()]
    return "\n".join(lines) + "\n"


def per_content(results: list[SequenceResult]) -> dict[str, dict[str, float]]:
    """Summary rows by content (:func:`avatarposer.data.dataset.clip_content` of each sequence name), sorted.

    Each row is :func:`avatarposer.evaluate.metrics.aggregate` of its sequences (the same keys as the overall
    row, ``sequences`` their count) plus ``frames``, the scored frames. The overall row is the mean of
    these rows weighted by ``sequences``.
    """
    groups: dict[str, list[SequenceResult]] = {}
    for r in results:
        groups.setdefault(clip_content(r.name), []).append(r)
    return {content: {**aggregate([r.metrics for r in group]),
                      "frames": sum(r.prediction.num_frames - FIRST_SCORED_FRAME for r in group)}
            for content, group in sorted(groups.items())}


def content_report(results: dict[str, list[SequenceResult]], physics: bool = False, track: bool = False
                   ) -> tuple[dict[str, dict[str, dict[str, float]]], str]:
    """:func:`per_content` of every method (method -> content -> metrics) and a Markdown table per method."""
    rows = {name: per_content(res) for name, res in results.items()}
    extra = (("sequences", "frames", "ms_per_frame") + (PHYSICS_COLUMNS if physics else ())
             + (TRACK_COLUMNS if track else ()))
    text = "".join(f"\nPer content, {name}:\n\n"
                   + markdown_table(by_content, extra).replace("| Method |", "| Content |", 1)
                   for name, by_content in rows.items())
    return rows, text
