"""Import and export single motions, and build a motion data set (``avatarposer data``).

Data set layout written by ``data build``::

    DIR/motions/<clip>.npz   one Motion file per clip (SMPL-22, AMASS semantics, DIR's fps)
    DIR/train.txt            clip files for training, paths relative to DIR, one per line
    DIR/test.txt             clip files for testing
    DIR/test_seen.txt        (content and performer splits) held-out takes of the training contents
    DIR/manifest.json        counts, durations, settings, sources, per-clip records and skip reasons

Sources are folders (searched recursively for ``.bvh`` and ``.npz``), tar
archives (``.tar``, ``.tar.xz``, ``.tar.gz``, ``.tar.bz2``; streamed, never
unpacked to disk), list files (``.txt``, one path per line, see
:func:`avatarposer.amass.read_split_list`) or single files. A ``.npz`` is an
AMASS file or already a Motion file. Clips that cannot be read are skipped
and listed with the reason.

Splits (``--split``): ``random`` puts a random ``test_fraction`` of the clips in
``test.txt``. ``content`` holds out whole contents (:func:`clip_content`; for
Bandai Namco by default the turning walks and the raised hands,
``BANDAI_HELD_OUT_CONTENTS``): every clip of a held-out content is a test clip, and
a random ``test_fraction`` of the other clips goes to ``test_seen.txt`` (unseen
takes of seen contents, the random-split column) and not into training.
``performer`` does the same with performers (:func:`clip_performer`). Every import
is put on the floor (:mod:`avatarposer.floor`) unless ``keep_height``.

Rebuilding is incremental: a clip is converted again only when its source
(size and mtime, or the archive member's), the settings or the code that
converts its file type (``converter_version``) changed.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import os
import re
import tarfile
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .amass import is_amass_file, load_amass, read_split_list
from .atomic import write_text
from .floor import place_on_floor
from .motion import DEFAULT_FPS, Motion

MANIFEST_VERSION = 1
MOTION_SUFFIXES = (".bvh", ".npz")
ARCHIVE_SUFFIXES = (".tar", ".tar.xz", ".txz", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2")
# Modules (and data) whose change alters converted clips, per source type; their hash is the converter version.
CONVERTER_FILES = {
    ".bvh": ("retarget.py", "bvh.py", "motion.py", "skeleton.py", "rotations.py", "floor.py", "splines.py", "fk.py",
             "maps"),
    ".npz": ("amass.py", "body_model.py", "motion.py", "skeleton.py", "rotations.py", "floor.py", "splines.py",
             "fk.py"),
}


def converter_version(suffix: str = ".bvh") -> str:
    """A short hash of the code (and joint maps) that turn ``suffix`` files into Motions."""
    digest = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for name in CONVERTER_FILES[suffix.lower()]:
        path = root / name
        for f in sorted(path.glob("*.json")) if path.is_dir() else [path]:
            if f.is_file():
                digest.update(f.name.encode() + b"\0" + f.read_bytes())
    return digest.hexdigest()[:16]


def load_motion_file(path: str | Path, fps: float = DEFAULT_FPS, joint_map=None, body_model_dir=None,
                     up: str | None = None, unit: str | None = None, keep_height: bool = False) -> Motion:
    """Read a ``.bvh`` (retargeted), AMASS ``.npz`` or Motion ``.npz`` as a Motion resampled to ``fps``.

    ``joint_map``, ``up``, ``unit`` apply to BVH (see :func:`avatarposer.retarget.retarget_bvh`),
    ``body_model_dir`` to AMASS (see :func:`avatarposer.amass.load_amass`). Imported BVH and
    AMASS motions are put on the floor (:mod:`avatarposer.floor`) unless ``keep_height``;
    Motion files are kept as they are.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        from .retarget import retarget_bvh

        return retarget_bvh(path, joint_map=joint_map, fps=fps, up=up, unit=unit, keep_height=keep_height)
    if suffix == ".npz":
        if is_amass_file(path):
            motion = load_amass(path, body_model_dir)
            return (motion if keep_height else place_on_floor(motion)).resample(fps)
        return Motion.load(path).resample(fps)
    raise ValueError(f"{path}: unsupported motion file type {path.suffix!r}; expected .bvh or .npz")


# ---------------------------------------------------------------- build ---

@dataclasses.dataclass(frozen=True)
class BuildSettings:
    """What converted clips depend on, besides their source bytes and the converter code."""

    fps: float = DEFAULT_FPS
    joint_map: str | None = None
    body_model_dir: str | None = None
    keep_height: bool = False

    def key(self) -> dict:
        """The settings as stored in the manifest; a change invalidates the cache."""
        map_hash = None
        if self.joint_map and Path(self.joint_map).is_file():
            map_hash = hashlib.sha256(Path(self.joint_map).read_bytes()).hexdigest()[:16]
        return {"fps": self.fps, "joint_map": self.joint_map, "joint_map_sha256": map_hash,
                "body_model_dir": self.body_model_dir, "keep_height": self.keep_height}


@dataclasses.dataclass(frozen=True)
class _Job:
    name: str
    source: str              # shown in the manifest: a path, or "archive.tar.xz:member"
    size: int
    mtime: float
    converter: str           # converter_version of the source's file type
    path: str | None = None  # the file on disk; None for an archive member (data holds its bytes)
    data: bytes | None = None
    cached: dict | None = None  # the previous record, still valid
    relative: str = ""          # the clip's path within its source (folders give performers)


def _convert(args: tuple[_Job, BuildSettings, str]) -> dict:
    """Convert one clip into ``out_dir/motions/<name>.npz``; returns its manifest record."""
    job, settings, out_dir = args
    if job.cached is not None:
        return {**job.cached, "cached": True}
    record = {"name": job.name, "source": job.source, "relative": job.relative, "size": job.size, "mtime": job.mtime,
              "converter": job.converter}
    path = job.path
    try:
        with contextlib.ExitStack() as stack, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if path is None:  # archive member: a temporary file with the member's own name
                tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="avatarposer-"))
                path = os.path.join(tmp, job.source.rsplit("/", 1)[-1].rsplit(":", 1)[-1])
                Path(path).write_bytes(job.data)
            motion = load_motion_file(path, settings.fps, settings.joint_map, settings.body_model_dir,
                                      keep_height=settings.keep_height)
            motion = dataclasses.replace(motion, source=job.source)
            motion.save(Path(out_dir) / "motions" / f"{job.name}.npz")
    except Exception as exc:  # a bad clip is reported and skipped, never fatal for the build
        reason = f"{type(exc).__name__}: {exc}"
        return {**record, "status": "skipped", "reason": reason.replace(path, job.source) if path else reason}
    notes = sorted({str(w.message) for w in caught})
    return {**record, "status": "ok", "file": f"motions/{job.name}.npz", "frames": motion.num_frames,
            "duration_s": round(motion.duration, 4), **({"warnings": notes} if notes else {})}


def _suffix(name: str) -> str:
    return ".bvh" if name.lower().endswith(".bvh") else ".npz"


def _is_archive(path: Path) -> bool:
    return path.is_file() and any(path.name.lower().endswith(s) for s in ARCHIVE_SUFFIXES)


def _is_motion(name: str) -> bool:
    return name.lower().endswith(MOTION_SUFFIXES)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "clip"


class _Names:
    """Clip names: the file stem, or its path joined by '__' when two stems collide."""

    def __init__(self):
        self.used: set[str] = set()

    def __call__(self, relative: str) -> str:
        parts = [p for p in re.split(r"[/\\]", relative) if p]
        parts[-1] = parts[-1].rsplit(".", 1)[0]
        for candidate in (_safe(parts[-1]), _safe("__".join(parts))):
            if candidate not in self.used:
                break
        else:
            candidate = next(f"{candidate}_{i}" for i in range(2, 10**6) if f"{candidate}_{i}" not in self.used)
        self.used.add(candidate)
        return candidate


def _expand(source: Path, amass_root: Path | None, out_dir: Path) -> list[tuple[str, Path]]:
    """(relative name, file) pairs of a non-archive source: a folder, a list file or one file."""
    if source.is_dir():
        files = sorted(p for p in source.rglob("*") if p.is_file() and _is_motion(p.name)
                       and out_dir.resolve() not in p.resolve().parents and not p.name.startswith("."))
        return [(p.relative_to(source).as_posix(), p) for p in files]
    if source.is_file() and source.suffix.lower() == ".txt":
        return [(_relative(p, amass_root or source.parent), p) for p in read_split_list(source, amass_root)]
    if source.is_file() and _is_motion(source.name):
        return [(source.name, source)]
    if not source.exists():
        raise FileNotFoundError(f"{source}: no such source (give a folder, a tar archive, a .txt list or a motion file)")
    raise ValueError(f"{source}: unsupported source; give a folder, a tar archive "
                     f"({', '.join(ARCHIVE_SUFFIXES)}), a .txt list or a .bvh/.npz file")


def _relative(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.name


def _file_info(path: Path) -> dict:
    st = path.stat()
    return {"size": st.st_size, "mtime": st.st_mtime}


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclasses.dataclass
class BuildReport:
    """What a build did. ``manifest`` is what was written to ``DIR/manifest.json``."""

    manifest: dict
    converted: int  # clips read from their source this time (written or skipped)
    cached: int     # clips whose earlier result was still valid
    seconds: float


def build_dataset(sources, out_dir: str | Path, fps: float = DEFAULT_FPS, test_fraction: float = 0.1,
                  seed: int = 0, workers: int = 2, joint_map: str | None = None,
                  body_model_dir: str | None = None, amass_root: str | None = None,
                  test_sources=(), progress: bool | None = None, split: str = "random", held_out=None,
                  keep_height: bool = False) -> BuildReport:
    """Convert every clip of ``sources`` into ``out_dir`` (layout in the module docstring).

    Args:
        sources: folders, tar archives, ``.txt`` lists or files.
        out_dir: the data set folder.
        fps: frame rate of the written motions.
        test_fraction: share of clips (by sorted name, permuted with ``seed``) put in
            ``test.txt``; ignored when ``test_sources`` is given.
        seed: seed of the random split.
        workers: processes converting clips; 1 converts in this process.
        joint_map: BVH joint map (built-in name or JSON file); None detects it.
        body_model_dir: SMPL-H models for AMASS subjects' own skeletons.
        amass_root: where relative (or foreign absolute) paths in list files are resolved.
        test_sources: sources whose clips form the test split (cross-dataset or
            fixed-list protocols); ``sources`` then all go to training.
        progress: show a progress bar; None shows it on a terminal.
        split: 'random', 'content' or 'performer' (module docstring); ignored with ``test_sources``.
        held_out: contents or performers to hold out (None: Bandai's default contents, else a
            random ``test_fraction`` of the groups).
        keep_height: keep the sources' vertical placement instead of the floor rule.
    """
    start = time.time()
    out_dir = Path(out_dir)
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test fraction must be in [0, 1), got {test_fraction}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    settings = BuildSettings(float(fps), joint_map, None if body_model_dir is None else str(body_model_dir),
                             bool(keep_height))
    key = settings.key()
    old = _read_manifest(out_dir)
    old_clips = old.get("clips", {}) if old.get("settings") == key else {}
    root = Path(amass_root) if amass_root is not None else None
    all_sources = [(Path(s), False) for s in sources] + [(Path(s), True) for s in test_sources]
    if not all_sources:
        raise ValueError("no sources given")
    for s, _ in all_sources:  # fail before any work on a misspelt source
        if not _is_archive(s):
            _expand(s, root, out_dir)

    names, test_names, source_info = _Names(), set(), []
    lock = threading.BoundedSemaphore(4 * max(1, workers))  # bounds the clips (and archive bytes) in flight
    stop = threading.Event()

    def reserve() -> bool:
        while not lock.acquire(timeout=0.2):
            if stop.is_set():
                return False
        return True

    versions = {suffix: converter_version(suffix) for suffix in CONVERTER_FILES}

    def cached(name, source, size, mtime):
        rec = old_clips.get(name)
        if rec and (rec.get("source"), rec.get("size"), rec.get("mtime"), rec.get("converter")) == (
                source, size, mtime, versions[_suffix(source)]) and (
                rec.get("status") != "ok" or (out_dir / rec["file"]).is_file()):
            return rec
        return None

    def jobs():
        for src, is_test in all_sources:
            info = {"path": str(src), "kind": "archive" if _is_archive(src) else "folder" if src.is_dir() else
                    "list" if src.suffix.lower() == ".txt" else "file", "split": "test" if is_test else "train"}
            if src.is_file():
                info.update(_file_info(src), sha256=_sha256(src))
            source_info.append(info)
            if _is_archive(src):
                with tarfile.open(src, "r|*") as tar:
                    for member in tar:
                        if not (member.isfile() and _is_motion(member.name)) or Path(member.name).name.startswith("."):
                            continue
                        name, label = names(member.name), f"{src.name}:{member.name}"
                        if is_test:
                            test_names.add(name)
                        rec = cached(name, label, member.size, float(member.mtime))
                        if not reserve():
                            return
                        data = None if rec else tar.extractfile(member).read()
                        yield (_Job(name, label, member.size, float(member.mtime), versions[_suffix(label)], None, data, rec,
                                    member.name), settings, str(out_dir))
            else:
                for rel, path in _expand(src, root, out_dir):
                    name = names(rel)
                    if is_test:
                        test_names.add(name)
                    size, mtime = (path.stat().st_size, path.stat().st_mtime) if path.is_file() else (-1, -1.0)
                    if not reserve():
                        return
                    yield (_Job(name, str(path), size, mtime, versions[_suffix(path.name)], str(path), None,
                                cached(name, str(path), size, mtime), rel), settings, str(out_dir))

    (out_dir / "motions").mkdir(parents=True, exist_ok=True)
    records: dict[str, dict] = {}
    bar = tqdm(desc=f"building {out_dir}", unit="clip", disable=(not progress) if progress is not None else None)
    with contextlib.ExitStack() as stack:
        if workers > 1:
            pool = stack.enter_context(multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker))
            stack.callback(stop.set)  # runs before the pool closes, so an interrupted build never hangs
            results = pool.imap_unordered(_convert, jobs())
        else:
            results = map(_convert, jobs())
        for rec in results:
            lock.release()
            records[rec["name"]] = rec
            bar.update()
            bar.set_postfix(skipped=sum(r["status"] != "ok" for r in records.values()), refresh=False)
    bar.close()

    manifest = _write_outputs(out_dir, records, old, key, versions, source_info, test_names, test_fraction, seed,
                              bool(test_sources), split, held_out)
    cached = sum(bool(r.pop("cached", False)) for r in records.values())
    return BuildReport(manifest, len(records) - cached, cached, time.time() - start)


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _read_manifest(out_dir: Path) -> dict:
    path = out_dir / "manifest.json"
    if not path.is_file():
        return {}
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}  # unreadable: rebuild everything
    return manifest if manifest.get("manifest_version") == MANIFEST_VERSION else {}


def split_names(names, test_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Deterministic random split of clip names: sorted, permuted by ``seed``, the first
    ``round(test_fraction * n)`` to test. Returns sorted (train, test)."""
    names = sorted(names)
    order = np.random.default_rng(seed).permutation(len(names))
    n_test = int(round(test_fraction * len(names)))
    test = {names[i] for i in order[:n_test]}
    return [n for n in names if n not in test], sorted(test)


SPLITS = ("random", "content", "performer")
# Bandai Namco dataset-2's held-out contents for ``--split content``: the turning walks and the raised hands.
BANDAI_HELD_OUT_CONTENTS = ("walk-turn-left", "walk-turn-right", "raise-up-both-hands", "raise-up-left-hand",
                            "raise-up-right-hand")
_BANDAI_NAME = re.compile(r"^dataset-\d+_(?P<content>[^_]+)_(?P<style>[^_]+)_(?P<take>\d+)$")
_TAKE_SUFFIX = re.compile(r"(_(poses|stageii|take|\d+))+$", re.IGNORECASE)


def clip_content(name: str) -> str:
    """The content (what is performed) of a clip name: Bandai Namco ``dataset-2_{content}_{style}_{id}``
    gives ``content``; other names give their file name without trailing take numbers and ``_poses``."""
    base = re.split(r"[/\\]", name)[-1]
    match = _BANDAI_NAME.match(base)
    if match:
        return match["content"]
    return _TAKE_SUFFIX.sub("", base) or base


def clip_performer(name: str) -> str:
    """The performer of a clip name: its folder (AMASS ``{dataset}/{subject}/...`` gives ``dataset/subject``);
    clips in no folder share the performer ``""``."""
    parts = [p for p in re.split(r"[/\\]", name) if p]
    return "/".join(parts[:-1])


def split_by_group(names, group_of, held_out, test_fraction: float, seed: int
                   ) -> tuple[list[str], list[str], list[str], list[str]]:
    """Hold out whole groups (contents or performers).

    Args:
        names: clip names. group_of: name -> group.
        held_out: the groups to hold out; None picks ``max(1, round(test_fraction * groups))``
            groups at random with ``seed``.
        test_fraction: share of the remaining clips held out as ``test_seen``.

    Returns:
        sorted (train, test, test_seen, held-out groups). Raises ValueError when a held-out group
        has no clip or nothing is left to train on.
    """
    groups = sorted({group_of(n) for n in names})
    if held_out is None:
        order = np.random.default_rng(seed).permutation(len(groups))
        held_out = [groups[i] for i in order[:max(1, int(round(test_fraction * len(groups))))]]
    held_out = sorted(set(held_out))
    unknown = [g for g in held_out if g not in groups]
    if unknown:
        raise ValueError(f"held-out group(s) {unknown} have no clip; groups in the data: {', '.join(groups)}")
    rest = [n for n in names if group_of(n) not in held_out]
    if not rest or len(groups) < 2:
        raise ValueError(f"cannot hold out {held_out}: nothing would be left to train on (groups: {', '.join(groups)})")
    train, seen = split_names(rest, test_fraction, seed)
    return train, sorted(n for n in names if group_of(n) in held_out), seen, held_out


def _write_outputs(out_dir: Path, records: dict, old: dict, key: dict, versions: dict, source_info: list,
                   test_names: set, test_fraction: float, seed: int, fixed_test: bool, split: str = "random",
                   held_out=None) -> dict:
    ok = {n: r for n, r in records.items() if r["status"] == "ok"}
    seen, split_info = [], {"method": split, "test_fraction": test_fraction, "seed": seed}
    if fixed_test:
        test = sorted(n for n in ok if n in test_names)
        train = sorted(n for n in ok if n not in test_names)
        split_info["method"] = "test sources"
    elif split == "random":
        train, test = split_names(ok, test_fraction, seed)
    else:
        if split == "content":
            group_of = clip_content
            if held_out is None and all(_BANDAI_NAME.match(n) for n in ok):  # the Bandai default, where present
                held_out = [c for c in BANDAI_HELD_OUT_CONTENTS if any(clip_content(n) == c for n in ok)] or None
        else:  # performers from the clip's folder within its source
            def group_of(n: str) -> str:
                return clip_performer(ok[n].get("relative") or n)
        train, test, seen, held = split_by_group(list(ok), group_of, held_out, test_fraction, seed)
        split_info["held_out"] = held
    for n in seen:
        ok[n]["split"] = "test_seen"
    for n in train:
        ok[n]["split"] = "train"
    for n in test:
        ok[n]["split"] = "test"
    # Clips of an earlier build that are no longer part of this one.
    for name, rec in old.get("clips", {}).items():
        if rec.get("status") == "ok" and name not in ok:
            with contextlib.suppress(FileNotFoundError):
                (out_dir / rec["file"]).unlink()
    frames = sum(r["frames"] for r in ok.values())
    seconds = sum(r["duration_s"] for r in ok.values())
    clips = {n: {k: v for k, v in records[n].items() if k != "cached"} for n in sorted(records)}
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "settings": key,
        "converter_versions": {k.lstrip("."): v for k, v in versions.items()},
        "split": split_info,
        "counts": {"clips": len(ok), "train": len(train), "test": len(test), "test_seen": len(seen),
                   "skipped": len(records) - len(ok)},
        "total_frames": frames,
        "duration_s": round(seconds, 3),
        "duration_h": round(seconds / 3600, 4),
        "fps": key["fps"],
        "sources": source_info,
        "skipped": {n: r["reason"] for n, r in clips.items() if r["status"] != "ok"},
        "clips": clips,
    }
    write_text(out_dir / "train.txt", "".join(f"{ok[n]['file']}\n" for n in train))
    write_text(out_dir / "test.txt", "".join(f"{ok[n]['file']}\n" for n in test))
    if seen:
        write_text(out_dir / "test_seen.txt", "".join(f"{ok[n]['file']}\n" for n in seen))
    else:
        with contextlib.suppress(FileNotFoundError):
            (out_dir / "test_seen.txt").unlink()
    write_text(out_dir / "manifest.json", json.dumps(manifest, indent=1) + "\n")
    return manifest


def read_dataset_list(out_dir: str | Path, split: str = "train") -> list[Path]:
    """Motion files of ``DIR/<split>.txt`` as absolute paths."""
    out_dir = Path(out_dir)
    path = out_dir / f"{split}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such split list (build the data set with `avatarposer data build`)")
    return [out_dir / line.strip() for line in path.read_text().splitlines() if line.strip()]
