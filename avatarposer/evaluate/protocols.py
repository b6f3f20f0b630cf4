"""The AvatarPoser evaluation protocols on AMASS and the paper's Table 1 layout.

Jiang et al., *AvatarPoser*, ECCV 2022, Sec. 4 (see ``docs/amass.md`` for the sources):

* protocol 1: ``PROTOCOL_1_SUBSETS`` (CMU, BMLrub, HDM05), each split at random
  90 % / 10 % into train / test by the official lists
  ``data_split/<subset>/{train,test}_split.txt`` (github.com/eth-siplab/AvatarPoser);
  one test row over the three subsets;
* protocol 2: train on every motion of ``PROTOCOL_2_TRAIN``, test on
  ``PROTOCOL_2_TEST`` (Transitions, HumanEva); one test row per test subset.

Subset folder names changed between AMASS releases (the official lists use the
2019 names, e.g. ``BioMotionLab_NTroje``; the current download names it ``BMLrub``):
``SUBSET_ALIASES`` lists the other names, and every function here accepts either.

Lists written here hold paths relative to the AMASS root, for
``avatarposer data build LIST --amass-root AMASS_DIR``.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path, PurePath

from ..atomic import write_text
from ..errors import AvatarPoserError
from .metrics import METRIC_BY_KEY, markdown_rows
from .runner import GROUND_TRUTH

PROTOCOL_1_SUBSETS: tuple[str, ...] = ("CMU", "BioMotionLab_NTroje", "MPI_HDM05")
PROTOCOL_2_TRAIN: tuple[str, ...] = ("CMU", "MPI_Limits", "TotalCapture", "Eyes_Japan_Dataset", "KIT",
                                     "BioMotionLab_NTroje", "BMLmovi", "EKUT", "ACCAD", "MPI_mosh", "SFU",
                                     "MPI_HDM05")
PROTOCOL_2_TEST: tuple[str, ...] = ("Transitions_mocap", "HumanEva")
# Official (2019 AMASS, data_split) name -> the names of later AMASS downloads.
SUBSET_ALIASES: dict[str, tuple[str, ...]] = {
    "BioMotionLab_NTroje": ("BMLrub",),
    "MPI_HDM05": ("HDM05",),
    "MPI_Limits": ("PosePrior",),
    "MPI_mosh": ("MoSh",),
    "Transitions_mocap": ("Transitions",),
    "Eyes_Japan_Dataset": ("EyesJapanDataset",),
}
# Table 1's columns: MPJRE [deg], MPJPE [cm], MPJVE [cm/s], Jitter [10^2 m/s^3].
TABLE_1_COLUMNS: tuple[str, ...] = ("mpjre", "mpjpe", "mpjve", "jitter")
_SHAPE_FILE = "shape.npz"  # per-subject body shape, no motion (the official CMU test list has one)


class AmassProtocolError(AvatarPoserError):
    """Split lists that do not match the AMASS folder, or evaluation results that do not fit the table.
    (Called ``ProtocolError`` until 2026-12; that name, kept for one release, warns.)"""


def __getattr__(name: str):
    if name == "ProtocolError":  # the old name, beside the wire protocol's live.protocol.ProtocolError
        warnings.warn("avatarposer.evaluate.protocols.ProtocolError is now AmassProtocolError", DeprecationWarning, stacklevel=2)
        return AmassProtocolError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def subset_names(subset: str) -> tuple[str, ...]:
    """The official name of ``subset`` and its other AMASS names (``SUBSET_ALIASES``)."""
    official = next((k for k, v in SUBSET_ALIASES.items() if subset == k or subset in v), subset)
    return (official, *SUBSET_ALIASES.get(official, ()))


def official_name(subset: str) -> str:
    """The 2019 AMASS name of a subset folder name (``BMLrub`` gives ``BioMotionLab_NTroje``)."""
    return subset_names(subset)[0]


def subset_folder(amass_root: str | Path, subset: str) -> Path:
    """The folder of ``subset`` under ``amass_root``, under whichever of its names exists.

    Raises:
        FileNotFoundError naming the names tried and the folders present.
    """
    root = Path(amass_root)
    for name in subset_names(subset):
        if (root / name).is_dir():
            return root / name
    present = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    raise FileNotFoundError(f"{root}: no AMASS subset folder {' or '.join(subset_names(subset))}; "
                            f"folders there: {', '.join(present) or 'none'}")


def localize_split_list(split_file: str | Path, amass_root: str | Path, subset: str) -> list[str]:
    """The motion files of an official split list as paths relative to ``amass_root``.

    Each line is an absolute path on the authors' machine, ``.../<subset>/<subject>/<take>_poses.npz``;
    the part after the subset folder is looked up in the local folder of ``subset`` (any of its
    names). ``shape.npz`` lines (no motion) are dropped.

    Raises:
        FileNotFoundError when the list is missing; AmassProtocolError naming the lines that give no
        file under ``amass_root`` (their count and the first few).
    """
    split_file = Path(split_file)
    if not split_file.is_file():
        raise FileNotFoundError(f"{split_file}: no such split list")
    root, folder = Path(amass_root), subset_folder(amass_root, subset)
    names = set(subset_names(subset))
    out, missing = [], []
    for line in split_file.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = PurePath(line.replace("\\", "/")).parts
        if parts[-1] == _SHAPE_FILE:
            continue
        cut = max((i for i, p in enumerate(parts) if p in names), default=None)
        if cut is None:
            raise AmassProtocolError(f"{split_file}: line {line!r} is not under a {' or '.join(subset_names(subset))} "
                                "folder")
        path = folder.joinpath(*parts[cut + 1:])
        if path.is_file():
            out.append(path.relative_to(root).as_posix())
        else:
            missing.append(line)
    if missing:
        raise AmassProtocolError(f"{split_file}: {len(missing)} of {len(missing) + len(out)} listed files are not under "
                            f"{folder}, e.g. {missing[:3]}")
    return out


def subset_motion_files(amass_root: str | Path, subset: str) -> list[str]:
    """Every motion ``.npz`` of one subset (``shape.npz`` excluded), sorted, relative to ``amass_root``."""
    root = Path(amass_root)
    folder = subset_folder(root, subset)
    return sorted(p.relative_to(root).as_posix() for p in folder.rglob("*.npz") if p.name != _SHAPE_FILE)


def write_protocol_lists(amass_root: str | Path, out_dir: str | Path, split_dir: str | Path | None = None,
                         protocols=(1, 2)) -> dict:
    """Write the file lists of the protocols into ``out_dir``, relative to ``amass_root``.

    Files: ``protocol1_train.txt``, ``protocol1_test.txt`` (from ``split_dir``, a copy of the
    official ``data_split`` folder: ``<subset>/{train,test}_split.txt``, the subset under its
    official name or an alias), ``protocol2_train.txt`` and ``protocol2_test_<subset>.txt``.

    Returns:
        ``{"protocol1": {"train": n, "test": n}, "protocol2": {"train": n, "test": {subset: n},
        "missing_train_subsets": [...]}}``. Protocol 2 trains on the ``PROTOCOL_2_TRAIN``
        subsets present; the absent ones are listed, not an error. A missing test subset is.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary: dict = {}
    if 1 in protocols:
        if split_dir is None:
            raise AmassProtocolError("protocol 1 needs the official split lists: give the data_split folder of "
                                "github.com/eth-siplab/AvatarPoser")
        lists = {"train": [], "test": []}
        for subset in PROTOCOL_1_SUBSETS:
            folder = next((Path(split_dir) / n for n in subset_names(subset) if (Path(split_dir) / n).is_dir()), None)
            if folder is None:
                raise FileNotFoundError(f"{split_dir}: no split folder {' or '.join(subset_names(subset))}")
            for phase in lists:
                lists[phase] += localize_split_list(folder / f"{phase}_split.txt", amass_root, subset)
        overlap = sorted(set(lists["train"]) & set(lists["test"]))
        if overlap:
            raise AmassProtocolError(f"protocol 1: {len(overlap)} files are in both a train and a test list, e.g. {overlap[:3]}")
        for phase, files in lists.items():
            write_text(out_dir / f"protocol1_{phase}.txt", "".join(f"{f}\n" for f in files))
        summary["protocol1"] = {phase: len(files) for phase, files in lists.items()}
    if 2 in protocols:
        train, missing = [], []
        for subset in PROTOCOL_2_TRAIN:
            try:
                train += subset_motion_files(amass_root, subset)
            except FileNotFoundError:
                missing.append(subset)
        if not train:
            raise AmassProtocolError(f"protocol 2: none of the training subsets {', '.join(PROTOCOL_2_TRAIN)} "
                                f"is under {amass_root}")
        write_text(out_dir / "protocol2_train.txt", "".join(f"{f}\n" for f in train))
        tests = {}
        for subset in PROTOCOL_2_TEST:
            files = subset_motion_files(amass_root, subset)
            write_text(out_dir / f"protocol2_test_{subset}.txt", "".join(f"{f}\n" for f in files))
            tests[subset] = len(files)
        summary["protocol2"] = {"train": len(train), "test": tests, "missing_train_subsets": missing}
    return summary


def write_subset_splits(data_dir: str | Path, subsets=PROTOCOL_2_TEST) -> dict[str, int]:
    """Write ``DATA_DIR/test_<subset>.txt``: the test clips of a built data set by AMASS subset.

    The subset of a clip is the first folder of its path within its source (``data build``'s
    manifest ``relative``, the path under ``--amass-root`` for list sources), under any of its names.
    Evaluate one with ``avatarposer eval --data DATA_DIR --split test_<subset>``.

    Raises:
        AmassProtocolError when a subset has no test clip.
    """
    data_dir = Path(data_dir)
    manifest = json.loads((data_dir / "manifest.json").read_text())
    groups: dict[str, list[str]] = {official_name(s): [] for s in subsets}
    for rec in manifest["clips"].values():
        if rec.get("status") == "ok" and rec.get("split") == "test":
            first = PurePath(rec.get("relative") or rec["name"]).parts[0]
            if official_name(first) in groups:
                groups[official_name(first)].append(rec["file"])
    empty = [s for s, files in groups.items() if not files]
    if empty:
        raise AmassProtocolError(f"{data_dir}: no test clip of {', '.join(empty)}")
    for subset, files in groups.items():
        write_text(data_dir / f"test_{subset}.txt", "".join(f"{f}\n" for f in sorted(files)))
    return {s: len(f) for s, f in groups.items()}


def _method_row(eval_json: str | Path) -> dict[str, float]:
    summary = json.loads(Path(eval_json).read_text())["summary"]
    methods = [name for name in summary if name != GROUND_TRUTH]
    if len(methods) != 1:
        raise AmassProtocolError(f"{eval_json}: expected the results of one checkpoint, got rows {methods}")
    return summary[methods[0]]


def table_1(rows: list[tuple[str, str, str | Path]]) -> str:
    """Table 1 of the paper from ``avatarposer eval --json`` files, one row per (protocol, test set).

    Args:
        rows: (protocol, test set, eval JSON) triples, each JSON the results of one checkpoint.
            Each protocol with several test sets gets a further row ``all``: the mean over
            all their sequences (each set's row weighted by its ``sequences``).

    Returns:
        A Markdown table: Protocol | Test set | MPJRE [deg] | MPJPE [cm] | MPJVE [cm/s] |
        Jitter [10^2 m/s^3] | Sequences.
    """
    headers = [f"{METRIC_BY_KEY[k].header} [{METRIC_BY_KEY[k].unit}]" for k in TABLE_1_COLUMNS]
    lines = []
    by_protocol: dict[str, list[tuple[str, dict]]] = {}
    for protocol, test_set, path in rows:
        by_protocol.setdefault(protocol, []).append((test_set, _method_row(path)))
    for protocol, sets in by_protocol.items():
        if len(sets) > 1:
            n = sum(r["sequences"] for _, r in sets)
            sets = sets + [("all", {k: sum(r[k] * r["sequences"] for _, r in sets) / n for k in TABLE_1_COLUMNS}
                            | {"sequences": n})]
        lines += [[protocol, test_set, *(float(r[k]) for k in TABLE_1_COLUMNS), int(r["sequences"])] for test_set, r in sets]
    return markdown_rows(["Protocol", "Test set", *headers, "Sequences"], lines, numeric_from=2)
