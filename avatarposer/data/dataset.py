"""Import and export single motions, and build a motion data set (``avatarposer data``).

Data set layout written by ``data build``::

    DIR/motions/<clip>.npz   one Motion file per clip (SMPL-22, AMASS semantics, DIR's fps)
    DIR/train.txt            clip files for training, paths relative to DIR, one per line
    DIR/test.txt             clip files for testing
    DIR/test_seen.txt        (content and performer splits) held-out takes of the training contents
    DIR/manifest.json        counts, durations, settings, sources, per-clip records and skip reasons

Sources are folders (searched recursively for ``.bvh``, ``.npz`` and DeepMimic
motions), tar archives (``.tar``, ``.tar.xz``, ``.tar.gz``, ``.tar.bz2``; streamed,
never unpacked to disk), list files (``.txt``, one path per line, see
:func:`avatarposer.data.amass.read_split_list`) or single files. A ``.npz`` is an
AMASS file or already a Motion file. A ``.txt`` or ``.json`` whose content is a
JSON object with a ``"Frames"`` key is a DeepMimic motion (humanoid3d character,
:mod:`avatarposer.data.deepmimic`); other ``.txt``/``.json`` files in folders and
archives (labels, lists) are not clips. Clips that cannot be read are skipped
and listed with the reason.

Splits (``--split``): ``random`` puts a random ``test_fraction`` of the clips in
``test.txt``. ``content`` holds out whole contents (:func:`clip_content`; for
Bandai Namco by default the turning walks and the raised hands,
``BANDAI_HELD_OUT_CONTENTS``): every clip of a held-out content is a test clip, and
a random ``test_fraction`` of the other clips goes to ``test_seen.txt`` (unseen
takes of seen contents, the random-split column) and not into training.
``performer`` does the same with performers (:func:`clip_performer`). Every import
is put on the floor (:mod:`avatarposer.data.floor`) unless ``keep_height``.

Rebuilding is incremental: a clip is converted again only when its source
(size and mtime, or the archive member's), the settings or the code that
converts its file type (``converter_version``) changed.

Nothing outside ``DIR`` is ever written or removed. The manifest records the
sha256 of every file a build writes (``clips.*.sha256``, ``lists``); a later
build removes an output it no longer needs (the clip of a removed source, a
``test_seen.txt``) only when it lies in ``DIR`` (``DIR/motions`` for clips),
is a plain file, not a link, and still has its recorded hash. Anything else a
manifest names is left alone with a warning naming it. A manifest that cannot
be read (not UTF-8, not JSON, nested too deep, wrong types) is ignored with a
warning: every clip is converted again and nothing is removed.
:func:`read_manifest` and :func:`read_dataset_list` read a folder strictly and
raise :class:`DatasetError` naming the file.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import math
import os
import re
import stat
import tarfile
import tempfile
import threading
import time
import warnings
from pathlib import Path, PurePosixPath

import numpy as np
from tqdm import tqdm

from ..atomic import write_json, write_text
from ..errors import AvatarPoserError
from ..geometry.skeleton import InputError
from .amass import is_amass_file, load_amass, read_split_list
from .floor import place_on_floor
from .motion import DEFAULT_FPS, Motion

MANIFEST_VERSION = 1
MAX_NAME_CHARS = 200  # clip names are cut to this (a file name may have 255 bytes, with the atomic temporary's affixes)
MAX_MANIFEST_BYTES = 1 << 28  # [bytes] 256 MiB; a manifest of 40,000 clips has about 20 MB
MAX_LIST_LINE_CHARS = 4096  # a split list's line: a path relative to the data set folder
SPLIT_LISTS = ("train.txt", "test.txt", "test_seen.txt")  # the split lists a build writes
MOTION_SUFFIXES = (".bvh", ".npz")
DEEPMIMIC_SUFFIXES = (".txt", ".json")  # DeepMimic motions; told from lists and labels by content ("Frames")
ARCHIVE_SUFFIXES = (".tar", ".tar.xz", ".txz", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2")
# Modules (and data) whose change alters converted clips, per source type; their hash is the converter version.
_GEOMETRY = ("geometry/skeleton.py", "geometry/rotations.py", "geometry/splines.py", "geometry/fk.py")
CONVERTER_FILES = {  # paths under avatarposer/
    ".bvh": ("data/retarget.py", "data/bvh.py", "data/motion.py", "data/floor.py", *_GEOMETRY, "data/maps"),
    ".npz": ("data/amass.py", "data/body_model.py", "data/motion.py", "data/floor.py", *_GEOMETRY),
    **dict.fromkeys(DEEPMIMIC_SUFFIXES, ("data/deepmimic.py", "data/motion.py", "data/floor.py", *_GEOMETRY)),
}


class DatasetError(InputError):
    """A data set folder, manifest or split list that cannot be used; the message names the file."""


def converter_version(suffix: str = ".bvh") -> str:
    """A short hash of the code (and joint maps) that turn ``suffix`` files into Motions."""
    digest = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]
    for name in CONVERTER_FILES[suffix.lower()]:
        path = root / name
        for f in sorted(path.glob("*.json")) if path.is_dir() else [path]:
            if f.is_file():
                digest.update(f.name.encode() + b"\0" + f.read_bytes())
    return digest.hexdigest()[:16]


def load_motion_file(path: str | Path, fps: float = DEFAULT_FPS, joint_map=None, body_model_dir=None,
                     up: str | None = None, unit: str | None = None, keep_height: bool = False,
                     fps_in: float | None = None, character=None) -> Motion:
    """Read a ``.bvh`` (retargeted), AMASS ``.npz``, Motion ``.npz`` or DeepMimic motion (``.txt``/``.json``,
    :mod:`avatarposer.data.deepmimic`; ``character``: its character file, default humanoid3d) as a Motion resampled
    to ``fps``.

    ``joint_map``, ``up``, ``unit`` apply to BVH (see :func:`avatarposer.data.retarget.retarget_bvh`),
    ``body_model_dir`` to AMASS (see :func:`avatarposer.data.amass.load_amass`). Imported BVH,
    AMASS and DeepMimic motions are put on the floor (:mod:`avatarposer.data.floor`) unless ``keep_height``;
    Motion files are kept as they are. ``fps_in`` [Hz], if given, is the file's true frame rate,
    read instead of the one it states (a header that is wrong, e.g. the acRNN salsa clips).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        from .retarget import retarget_bvh

        return retarget_bvh(path, joint_map=joint_map, fps=fps, up=up, unit=unit, keep_height=keep_height,
                            fps_in=fps_in)
    if suffix == ".npz":
        if is_amass_file(path):
            motion = _with_fps(load_amass(path, body_model_dir), fps_in)
            motion.resampled_frames(fps)  # a refused resample fails before the floor is found
            return (motion if keep_height else place_on_floor(motion)).resample(fps)
        return _with_fps(Motion.load(path), fps_in).resample(fps)
    if _is_motion(path.name, path):  # a DeepMimic .txt/.json, by content
        from .deepmimic import load_deepmimic

        motion = _with_fps(load_deepmimic(path, character), fps_in)
        return (motion if keep_height else place_on_floor(motion)).resample(fps)
    raise AvatarPoserError(f"{path}: unsupported motion file type {path.suffix!r}; expected .bvh, .npz or a DeepMimic "
                           "motion (.txt/.json, a JSON object with \"Frames\")")


def _with_fps(motion: Motion, fps_in: float | None) -> Motion:
    return motion if fps_in is None else dataclasses.replace(motion, fps=float(fps_in))


def parse_fps_overrides(items) -> tuple[tuple[str, float], ...]:
    """``["salsa/=60", "*.bvh=30", "120"]`` -> ``(("salsa/", 60.0), ("*.bvh", 30.0), ("*", 120.0))``.

    Each item is ``PATTERN=FPS`` (a bare ``FPS`` is ``*=FPS``): clips whose path within their source
    matches PATTERN (:func:`fps_override`) are read at FPS [Hz] whatever their header says. Raises
    ValueError for a malformed item or a rate outside ``skeleton.FPS_RANGE``.
    """
    from ..geometry.skeleton import FPS_RANGE, clip_text

    rules = []
    for item in items:
        pattern, sep, value = str(item).rpartition("=")
        pattern = pattern if sep else "*"
        try:
            fps = float(value)
        except ValueError:
            fps = math.nan
        if not pattern or not (FPS_RANGE[0] <= fps <= FPS_RANGE[1]):
            raise AvatarPoserError(f"frame-rate override {clip_text(repr(item), 80)}: expected PATTERN=FPS (e.g. "
                                   f"salsa/=60) with FPS in {FPS_RANGE[0]:g}-{FPS_RANGE[1]:g} Hz")
        rules.append((pattern, fps))
    return tuple(rules)


def fps_override(relative: str, rules) -> float | None:
    """The source frame rate [Hz] the first matching rule of :func:`parse_fps_overrides` gives a clip, or None.

    ``relative`` is the clip's path within its source (an archive member's name, a path below a folder).
    A pattern is a glob (``fnmatch``: ``*`` also crosses ``/``) matched against that path and against
    every tail of it that starts at a folder: ``salsa/`` (a trailing ``/`` means everything below)
    matches ``cmu-acrnn-bvh/salsa/01.bvh``, and so does ``salsa/*.bvh``.
    """
    import fnmatch

    relative = str(relative).replace("\\", "/")
    for pattern, fps in rules:
        glob = pattern + "*" if pattern.endswith("/") else pattern
        if fnmatch.fnmatchcase(relative, glob) or fnmatch.fnmatchcase(relative, "*/" + glob):
            return fps
    return None


# ---------------------------------------------------------------- build ---

@dataclasses.dataclass(frozen=True)
class BuildSettings:
    """What converted clips depend on, besides their source bytes and the converter code."""

    fps: float = DEFAULT_FPS
    joint_map: str | None = None
    body_model_dir: str | None = None
    keep_height: bool = False
    fps_in: tuple[tuple[str, float], ...] = ()  # source frame-rate overrides (parse_fps_overrides)

    def key(self) -> dict:
        """The settings as stored in the manifest; a change invalidates the cache."""
        map_hash = None
        if self.joint_map and Path(self.joint_map).is_file():
            map_hash = hashlib.sha256(Path(self.joint_map).read_bytes()).hexdigest()[:16]
        return {"fps": self.fps, "joint_map": self.joint_map, "joint_map_sha256": map_hash,
                "body_model_dir": self.body_model_dir, "keep_height": self.keep_height,
                **({"fps_in": [list(rule) for rule in self.fps_in]} if self.fps_in else {})}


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
    dataset: str = ""           # the data set it comes from (:func:`dataset_name` of its source)


def _convert(args: tuple[_Job, BuildSettings, str]) -> dict:
    """Convert one clip into ``out_dir/motions/<name>.npz``; returns its manifest record."""
    job, settings, out_dir = args
    if job.cached is not None:
        return {**job.cached, "cached": True, "dataset": job.dataset}
    record = {"name": job.name, "source": job.source, "relative": job.relative, "dataset": job.dataset,
              "size": job.size, "mtime": job.mtime, "converter": job.converter}
    path = job.path
    try:
        with contextlib.ExitStack() as stack, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if path is None:  # archive member: a temporary file with the member's own name
                tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="avatarposer-"))
                base = job.source.rsplit("/", 1)[-1].rsplit(":", 1)[-1]
                if len(base.encode("utf-8", "surrogatepass")) > MAX_NAME_CHARS:  # a name too long for a file
                    base = _safe(Path(base).stem) + _suffix(base)
                path = os.path.join(tmp, base)
                Path(path).write_bytes(job.data)
            fps_in = fps_override(job.relative, settings.fps_in)
            if fps_in is not None:
                record["fps_in"] = fps_in
            motion = load_motion_file(path, settings.fps, settings.joint_map, settings.body_model_dir,
                                      keep_height=settings.keep_height, fps_in=fps_in)
            motion = dataclasses.replace(motion, source=job.source)
            written = motion.save(Path(out_dir) / "motions" / f"{job.name}.npz")
            digest = _sha256(written)  # what a later build checks before it removes the file
    except Exception as exc:  # a bad clip is reported and skipped, never fatal for the build
        reason = f"{type(exc).__name__}: {exc}"
        return {**record, "status": "skipped", "reason": reason.replace(path, job.source) if path else reason}
    notes = sorted({str(w.message) for w in caught})
    return {**record, "status": "ok", "file": f"motions/{job.name}.npz", "sha256": digest, "frames": motion.num_frames,
            "duration_s": round(motion.duration, 4), **({"warnings": notes} if notes else {})}


def _suffix(name: str) -> str:
    return next((s for s in (".bvh", *DEEPMIMIC_SUFFIXES) if name.lower().endswith(s)), ".npz")


def _is_archive(path: Path) -> bool:
    return path.is_file() and any(path.name.lower().endswith(s) for s in ARCHIVE_SUFFIXES)


def _is_motion(name: str, content=None) -> bool:
    """Whether ``name`` is a motion: a .bvh or .npz, or a .txt/.json whose ``content`` (its path or bytes) is a
    DeepMimic motion (:func:`avatarposer.data.deepmimic.is_deepmimic_file`; without ``content``, no)."""
    from .deepmimic import is_deepmimic_file

    lower = name.lower()
    return lower.endswith(MOTION_SUFFIXES) or (content is not None and lower.endswith(DEEPMIMIC_SUFFIXES)
                                               and is_deepmimic_file(content))


def _safe(text: str) -> str:
    """``text`` as a file name: letters, digits, '.', '_', '-', at most ``MAX_NAME_CHARS`` characters."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._")[:MAX_NAME_CHARS].rstrip("._") or "clip"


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
        files = sorted(p for p in source.rglob("*") if p.is_file() and _is_motion(p.name, p)
                       and out_dir.resolve() not in p.resolve().parents and not p.name.startswith("."))
        return [(p.relative_to(source).as_posix(), p) for p in files]
    if source.is_file() and _is_motion(source.name, source):  # a DeepMimic .txt is a motion, not a list
        return [(source.name, source)]
    if source.is_file() and source.suffix.lower() == ".txt":
        return [(_relative(p, amass_root or source.parent), p) for p in read_split_list(source, amass_root)]
    if not source.exists():
        raise FileNotFoundError(f"{source}: no such source (give a folder, a tar archive, a .txt list or a motion file)")
    raise AvatarPoserError(f"{source}: unsupported source; give a folder, a tar archive "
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
                  keep_height: bool = False, fps_in=()) -> BuildReport:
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
        fps_in: source frame-rate overrides, ``PATTERN=FPS`` strings or (pattern, fps) pairs
            (:func:`parse_fps_overrides`, :func:`fps_override`; a clip's record notes its ``fps_in``).
    """
    start = time.time()
    out_dir = Path(out_dir)
    _check_output_folder(out_dir)
    if not 0.0 <= test_fraction < 1.0:
        raise AvatarPoserError(f"test fraction must be in [0, 1), got {test_fraction}")
    if split not in SPLITS:
        raise AvatarPoserError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    rules = tuple((str(p), float(f)) for p, f in (r if isinstance(r, tuple) else parse_fps_overrides([r])[0]
                                                  for r in fps_in))
    settings = BuildSettings(float(fps), joint_map, None if body_model_dir is None else str(body_model_dir),
                             bool(keep_height), rules)
    key = settings.key()
    old = _read_manifest(out_dir)
    old_clips = old.get("clips", {}) if old.get("settings") == key else {}
    root = Path(amass_root) if amass_root is not None else None
    all_sources = [(Path(s), False) for s in sources] + [(Path(s), True) for s in test_sources]
    if not all_sources:
        raise AvatarPoserError("no sources given")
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
                rec.get("status") != "ok" or _is_clip_output(out_dir, name, rec.get("file"))):
            return rec
        return None

    def jobs():
        for src, is_test in all_sources:
            info = {"path": str(src), "kind": "archive" if _is_archive(src) else "folder" if src.is_dir() else
                    "list" if src.suffix.lower() == ".txt" and not _is_motion(src.name, src) else "file",
                    "split": "test" if is_test else "train"}
            if src.is_file():
                info.update(_file_info(src), sha256=_sha256(src))
            source_info.append(info)
            if _is_archive(src):
                with tarfile.open(src, "r|*") as tar:
                    for member in tar:
                        if not member.isfile() or Path(member.name).name.startswith("."):
                            continue
                        data = None  # a .txt/.json is read to tell a DeepMimic motion by its content
                        if not _is_motion(member.name) and member.name.lower().endswith(DEEPMIMIC_SUFFIXES):
                            data = tar.extractfile(member).read()
                        if not _is_motion(member.name, data):
                            continue
                        name, label = names(member.name), f"{src.name}:{member.name}"
                        if is_test:
                            test_names.add(name)
                        rec = cached(name, label, member.size, float(member.mtime))
                        if not reserve():
                            return
                        data = None if rec else data if data is not None else tar.extractfile(member).read()
                        yield (_Job(name, label, member.size, float(member.mtime), versions[_suffix(label)], None, data, rec,
                                    member.name, dataset_name(src)), settings, str(out_dir))
            else:
                for rel, path in _expand(src, root, out_dir):
                    name = names(rel)
                    if is_test:
                        test_names.add(name)
                    size, mtime = (path.stat().st_size, path.stat().st_mtime) if path.is_file() else (-1, -1.0)
                    if not reserve():
                        return
                    yield (_Job(name, str(path), size, mtime, versions[_suffix(path.name)], str(path), None,
                                cached(name, str(path), size, mtime), rel, dataset_name(src)), settings, str(out_dir))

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


# ---------------------------------------------------- outputs and manifest ---

def _brief(value, limit: int = 80) -> str:
    """A short repr of ``value`` for messages."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_output_folder(out_dir: Path) -> None:
    """Refuse, before any work, an output folder whose outputs would not be plain files inside it."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DatasetError(f"{out_dir}: not a folder; give the data set folder to write")
    motions = out_dir / "motions"
    if motions.is_symlink() or (motions.exists() and not motions.is_dir()):
        raise DatasetError(f"{motions}: a link or a file, not a folder; data build writes clips only into a "
                           "folder of its own inside the output folder")
    for name in ("manifest.json", *SPLIT_LISTS):
        path = out_dir / name
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise DatasetError(f"{path}: a link or a folder, not a file; data build replaces only files it wrote")


def _is_clip_output(out_dir: Path, name: str, file) -> bool:
    """Whether ``file`` (a manifest record's) is clip ``name``'s own output, a plain file ``DIR/motions/<name>.npz``."""
    if file != f"motions/{name}.npz" or not re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9._-]*", name):
        return False
    try:
        return stat.S_ISREG(os.lstat(out_dir / file).st_mode)
    except (OSError, ValueError):
        return False


def _why_not_removable(out_dir: Path, relative, digest, folder: str, keep) -> str | None:
    """Why the output ``out_dir/relative`` may not be removed ('' when it is already gone), or None when it may."""
    if not isinstance(relative, str) or not relative or "\0" in relative:
        return "not a file name"
    rel = PurePosixPath(relative)
    if rel.is_absolute() or ".." in rel.parts:
        return "outside the data set folder"
    path = out_dir / rel
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        return ""
    except OSError as exc:  # a name too long, a component that is a file
        return f"cannot be checked ({exc.strerror})"
    if stat.S_ISLNK(info.st_mode):
        return "a symbolic link, not a file data build wrote"
    if not stat.S_ISREG(info.st_mode):
        return "not a plain file"
    resolved = path.resolve()
    if resolved.parent != (out_dir / folder).resolve():
        return f"not in {out_dir / folder}"
    if resolved in keep:
        return "the output of a clip of this build"
    if not isinstance(digest, str):
        return "the manifest records no content hash for it"
    if _sha256(resolved) != digest:
        return "changed since data build wrote it (its sha256 differs from the manifest's)"
    return None


def _remove_output(out_dir: Path, relative, digest, folder: str = "", keep=frozenset()) -> bool:
    """Remove ``out_dir/relative``, an output of an earlier build, if it provably is the file that build wrote.

    It must lie directly in ``out_dir/folder``, be a plain file (not a link), not be in ``keep``
    (resolved paths) and have the sha256 ``digest`` the manifest recorded. Anything else is left
    alone with a warning naming it. Returns whether the file was removed.
    """
    why = _why_not_removable(out_dir, relative, digest, folder, keep)
    if why is None:
        with contextlib.suppress(FileNotFoundError):
            (out_dir / relative).unlink()
        return True
    if why:
        shown = relative if isinstance(relative, str) else _brief(relative)
        shown = shown if PurePosixPath(shown).is_absolute() else f"{out_dir}/{shown}"
        shown = shown if len(shown) <= 240 else shown[:237] + "..."
        warnings.warn(f"{shown}: left alone, not removed by data build: {why}")
    return False


# Types of the manifest record fields the build reads (a bool is no int here).
_RECORD_TYPES = {"name": str, "source": str, "relative": str, "size": int, "mtime": (int, float), "converter": str,
                 "status": str, "file": str, "sha256": str, "frames": int, "duration_s": (int, float), "split": str,
                 "reason": str, "warnings": list}


def _finite(x) -> bool:
    try:
        return math.isfinite(x)
    except OverflowError:  # an int of hundreds of digits
        return False


def _load_manifest(path: Path) -> dict:
    """``path`` (a manifest.json) parsed and its structure checked; raises DatasetError naming it."""
    try:
        size = path.stat().st_size
        if size > MAX_MANIFEST_BYTES:
            raise DatasetError(f"{path}: {size} bytes, over the {MAX_MANIFEST_BYTES} a manifest may have")
        text = path.read_bytes().decode("utf-8")
        manifest = json.loads(text)
    except DatasetError:
        raise
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        raise DatasetError(f"{path}: JSON nested too deep") from None
    except (OSError, ValueError) as exc:  # unreadable; a number of thousands of digits
        raise DatasetError(f"{path}: cannot read as JSON ({_brief(str(exc), 160)[1:-1]})") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path}: a manifest is a JSON object, got {type(manifest).__name__}")
    if manifest.get("manifest_version") != MANIFEST_VERSION:
        raise DatasetError(f"{path}: manifest_version {_brief(manifest.get('manifest_version'))}; "
                           f"this version reads {MANIFEST_VERSION}")
    clips, lists = manifest.get("clips", {}), manifest.get("lists", {})
    if not isinstance(clips, dict) or not isinstance(lists, dict):
        raise DatasetError(f"{path}: 'clips' and 'lists' must be JSON objects")
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in lists.items()):
        raise DatasetError(f"{path}: 'lists' must map split list names to sha256 strings")
    for name, rec in clips.items():
        if not isinstance(rec, dict):
            raise DatasetError(f"{path}: clip {_brief(name)}: a record is a JSON object, got {type(rec).__name__}")
        for key, types in _RECORD_TYPES.items():
            value = rec.get(key)
            if key in rec and (not isinstance(value, types) or isinstance(value, bool)):
                raise DatasetError(f"{path}: clip {_brief(name)}: {key} {_brief(value)} must be of type "
                                   f"{getattr(types, '__name__', 'number')}")
        required = ("status", "file", "frames", "duration_s") if rec.get("status") == "ok" else ("status", "reason")
        missing = [k for k in required if k not in rec]
        if missing or rec["status"] not in ("ok", "skipped"):
            raise DatasetError(f"{path}: clip {_brief(name)}: status must be 'ok' (with file, frames, duration_s) or "
                               f"'skipped' (with reason); missing {missing}")
        if rec["status"] == "ok" and not (_finite(rec["duration_s"]) and rec["frames"] >= 0):
            raise DatasetError(f"{path}: clip {_brief(name)}: frames and duration_s must be finite and >= 0")
    return manifest


def read_manifest(out_dir: str | Path) -> dict:
    """``DIR/manifest.json`` of a data set, checked: UTF-8 JSON of the types :func:`build_dataset` writes, and
    every clip file a path inside ``DIR``. Raises DatasetError naming the file (FileNotFoundError when absent)."""
    path = Path(out_dir) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such manifest (build the data set with `avatarposer data build`)")
    manifest = _load_manifest(path)
    for name, rec in manifest["clips"].items():
        if rec["status"] == "ok":
            problem = _relative_problem(rec["file"])
            if problem:
                raise DatasetError(f"{path}: clip {_brief(name)}: file {_brief(rec['file'])}: {problem}")
    return manifest


def _read_manifest(out_dir: Path) -> dict:
    """The previous build's manifest, or {} (with a warning when it cannot be read: everything is rebuilt)."""
    path = out_dir / "manifest.json"
    if not path.is_file():
        return {}
    try:
        return _load_manifest(path)
    except DatasetError as exc:
        warnings.warn(f"{exc}; the old manifest is ignored: every clip is converted again and no earlier output "
                      "is removed")
        return {}


def _relative_problem(line: str) -> str | None:
    """Why ``line`` is no path relative to a data set folder (None when it is one)."""
    if len(line) > MAX_LIST_LINE_CHARS:
        return f"longer than {MAX_LIST_LINE_CHARS} characters"
    if any(ord(c) < 32 or ord(c) == 127 for c in line):
        return "holds control characters"
    rel = PurePosixPath(line)
    if rel.is_absolute() or line.startswith("\\") or re.match(r"^[A-Za-z]:", line):
        return "an absolute path, not one relative to the data set folder"
    if ".." in rel.parts:
        return "leads out of the data set folder ('..')"
    if any(len(part.encode("utf-8", "surrogatepass")) > 255 for part in rel.parts):
        return "a file or folder name longer than 255 bytes"
    return None


def split_names(names, test_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Deterministic random split of clip names: sorted, permuted by ``seed``, the first
    ``round(test_fraction * n)`` to test. Returns sorted (train, test)."""
    names = sorted(names)
    order = np.random.default_rng(seed).permutation(len(names))
    n_test = int(round(test_fraction * len(names)))
    test = {names[i] for i in order[:n_test]}
    return [n for n in names if n not in test], sorted(test)


SPLITS = ("random", "content", "performer", "dataset")
# Bandai Namco dataset-2's held-out contents for ``--split content``: the turning walks and the raised hands.
BANDAI_HELD_OUT_CONTENTS = ("walk-turn-left", "walk-turn-right", "raise-up-both-hands", "raise-up-left-hand",
                            "raise-up-right-hand")
_BANDAI_NAME = re.compile(r"^dataset-\d+_(?P<content>[^_]+)_(?P<style>[^_]+)_(?P<take>\d+)$")
_TAKE_SUFFIX = re.compile(r"(_(poses|stageii|take|\d+))+$", re.IGNORECASE)


def dataset_name(source: str | Path) -> str:
    """The data set a source is (``--split dataset`` groups and ``--held-out`` names): an archive's
    name without its suffix (``cmu-acrnn-bvh.tar.xz`` gives ``cmu-acrnn-bvh``), a folder's name, a
    file's or list's stem."""
    name = Path(source).name
    for suffix in sorted(ARCHIVE_SUFFIXES, key=len, reverse=True):
        if name.lower().endswith(suffix):
            return name[:-len(suffix)]
    return name if Path(source).is_dir() else Path(name).stem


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
        raise AvatarPoserError(f"held-out group(s) {unknown} have no clip; groups in the data: {', '.join(groups)}")
    rest = [n for n in names if group_of(n) not in held_out]
    if not rest or len(groups) < 2:
        raise AvatarPoserError(f"cannot hold out {held_out}: nothing would be left to train on (groups: "
                               f"{', '.join(groups)})")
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
        elif split == "dataset":
            def group_of(n: str) -> str:
                return ok[n].get("dataset", "")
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
    # Clips of an earlier build that are no longer part of this one: removed only when provably its output.
    keep = {(out_dir / r["file"]).resolve() for r in ok.values()}
    for name, rec in old.get("clips", {}).items():
        if rec.get("status") == "ok" and name not in ok:
            _remove_output(out_dir, rec.get("file"), rec.get("sha256"), "motions", keep)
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
        "lists": {},  # sha256 of each split list written
        "clips": clips,
    }
    lists = {"train.txt": train, "test.txt": test, "test_seen.txt": seen}
    datasets = sorted({r.get("dataset", "") for r in ok.values()})
    if len(datasets) > 1 and not fixed_test:  # leave-one-data-set-out: train on the others, test on this one
        for name in datasets:
            lists[f"test_{_safe(name)}.txt"] = sorted(n for n in ok if ok[n].get("dataset") == name)
            lists[f"train_without_{_safe(name)}.txt"] = sorted(n for n in ok if ok[n].get("dataset") != name)
        split_info["leave_one_out"] = sorted({_safe(r.get("dataset", "")) for r in ok.values()})
    for list_name, digest in old.get("lists", {}).items():  # an earlier build's lists this one does not write
        if list_name not in lists:
            _remove_output(out_dir, list_name, digest)
    for list_name, members in lists.items():
        if members or list_name != "test_seen.txt":
            write_text(out_dir / list_name, "".join(f"{ok[n]['file']}\n" for n in members))
            manifest["lists"][list_name] = _sha256(out_dir / list_name)
        else:
            _remove_output(out_dir, list_name, old.get("lists", {}).get(list_name))
    write_json(out_dir / "manifest.json", manifest)
    return manifest


def read_dataset_list(out_dir: str | Path, split: str = "train") -> list[Path]:
    """Motion files of ``DIR/<split>.txt``, as paths under ``DIR``.

    Raises FileNotFoundError for a missing list, DatasetError naming the list (and the line) for a
    split name that is no plain name, a list that is not UTF-8, or a line that is no path inside
    ``DIR`` (absolute, with '..', control characters, a name over 255 bytes).
    """
    out_dir = Path(out_dir)
    if not isinstance(split, str) or not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,100}", split):
        raise DatasetError(f"{out_dir}: split {_brief(split)} is not a split name such as train, test or test_seen")
    path = out_dir / f"{split}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such split list (build the data set with `avatarposer data build`)")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    files = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        problem = _relative_problem(line)
        if problem:
            raise DatasetError(f"{path}: line {number}: {_brief(line)}: {problem}")
        files.append(out_dir / line)
    return files
