"""Sizes and dtypes of an ``.npz``'s arrays, read from their ``.npy`` headers before anything is loaded.

``np.load`` allocates what a member's header declares: a few kilobytes of zip
(a "zip bomb" of zeros, or a header promising 10^9 frames over a truncated
payload) can make it take gigabytes. Every ``.npz`` reader (motions, tracker
logs, AMASS files) calls :func:`read_npz_headers` first; it reads only the
zip directory and each member's header (numpy's ``read_magic`` /
``read_array_header_*``), and refuses, with the reader's own error class:

* object arrays (pickles; never loaded here, see :mod:`avatarposer.data.safe_pickle`);
* an array whose leading dimension (frames) exceeds ``max_frames``
  (:data:`avatarposer.geometry.skeleton.MAX_FRAMES` by default);
* an array over ``max_bytes`` (:data:`MAX_ARRAY_BYTES`), or members over
  :data:`MAX_TOTAL_BYTES` together, by the declared shape and by the zip's declared
  uncompressed size, before any data is decompressed;
* members that are not ``.npy`` arrays (``np.load`` would return their whole
  decompressed bytes), more than :data:`MAX_MEMBERS` members, damaged headers.
"""
from __future__ import annotations

import dataclasses
import math
import os
import zipfile
from pathlib import Path

import numpy as np

from ..errors import AvatarPoserError
from ..geometry.skeleton import MAX_FRAMES

MAX_ARRAY_BYTES = 1 << 29  # [bytes] 512 MiB: one array of an .npz; a MAX_FRAMES-frame motion's poses in float64 fit
MAX_TOTAL_BYTES = 1 << 30  # [bytes] 1 GiB: all arrays of one .npz together
MAX_MEMBERS = 256  # arrays in one .npz; the project's files have 5-20
MAX_HEADER_BYTES = 1 << 16  # [bytes] .npy magic and header before the data (numpy caps the header at 10 kB)
_NPY_MAGIC = b"\x93NUMPY"


@dataclasses.dataclass(frozen=True)
class NpyHeader:
    """What a ``.npy`` header declares: ``shape``, ``dtype`` and whether the data are Fortran-ordered."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool

    @property
    def nbytes(self) -> int:
        """Bytes of the array data the header declares (exact Python integer, no overflow)."""
        return math.prod(self.shape) * self.dtype.itemsize


def _short(value, limit: int = 120) -> str:
    text = str(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_npy_header(fp, where: str = "array", error: type[Exception] = ValueError) -> NpyHeader:
    """The header of the ``.npy`` stream ``fp`` (positioned at its start), leaving ``fp`` at the data.

    Raises ``error`` naming ``where`` for a stream that is not ``.npy`` or whose header is damaged.
    """
    try:
        major, minor = np.lib.format.read_magic(fp)
        if (major, minor) == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        elif (major, minor) == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
        else:
            raise AvatarPoserError(f"unsupported .npy format version {major}.{minor}")
    except Exception as exc:  # not .npy, a damaged or oversized header, a damaged zip stream
        raise error(f"{where}: not a readable .npy array ({type(exc).__name__}: {_short(exc)})") from None
    if any(d < 0 for d in shape):
        raise error(f"{where}: .npy header declares a negative shape {_short(shape)}")
    return NpyHeader(tuple(shape), dtype, bool(fortran))


def read_npz_headers(path: str | os.PathLike, error: type[Exception] = ValueError, *,
                     max_frames: int = MAX_FRAMES, max_bytes: int = MAX_ARRAY_BYTES,
                     max_total_bytes: int = MAX_TOTAL_BYTES, allow_object: bool = False) -> dict[str, NpyHeader]:
    """{key: :class:`NpyHeader`} of the ``.npz`` at ``path`` (keys as ``np.load`` names them), loading no data.

    Checks every member against the limits in the module docstring (``max_frames`` for the leading
    dimension of arrays with one or more dimensions) and raises ``error`` naming the file and the member.
    A file that is no zip archive gives ``{}`` (``np.load`` then says what it is, in the reader's
    words), except a bare ``.npy`` array, which raises ``error`` ("a single .npy array").
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            start = f.read(len(_NPY_MAGIC))
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    if start == _NPY_MAGIC:
        raise error(f"{path}: a single .npy array, not an .npz archive")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError, NotImplementedError):
        return {}  # NotImplementedError: a zip version or compression this Python cannot read
    headers: dict[str, NpyHeader] = {}
    total = 0
    with archive:
        infos = archive.infolist()
        if len(infos) > MAX_MEMBERS:
            raise error(f"{path}: {len(infos)} arrays in one .npz, more than the {MAX_MEMBERS} a reader takes")
        for info in infos:
            key = info.filename.removesuffix(".npy")
            where = f"{path}: {_short(key, 60)!r}"
            if info.file_size > max_bytes + MAX_HEADER_BYTES:
                raise error(f"{where} unpacks to {info.file_size / 2**20:.0f} MiB, over the "
                            f"{max_bytes / 2**20:.0f} MiB cap on one array")
            try:
                with archive.open(info) as member:
                    header = read_npy_header(member, where, error)
            except error:
                raise
            except Exception as exc:  # encrypted or damaged members, unsupported compression
                raise error(f"{where}: cannot read as .npz ({type(exc).__name__}: {_short(exc)})") from None
            if header.dtype.hasobject and not allow_object:
                raise error(f"{where} is an object array (a pickle); arrays of numbers only "
                            "(pickled data is never loaded)")
            if header.shape and header.shape[0] > max_frames:
                raise error(f"{where} has {header.shape[0]} frames (shape {_short(header.shape)}), over the "
                            f"{max_frames} frame cap")
            if header.nbytes > max_bytes:
                raise error(f"{where} declares shape {_short(header.shape)} {header.dtype.str} "
                            f"({header.nbytes / 2**20:.0f} MiB), over the {max_bytes / 2**20:.0f} MiB cap on one array")
            total += header.nbytes
            if total > max_total_bytes:
                raise error(f"{path}: its arrays declare over {max_total_bytes / 2**20:.0f} MiB together")
            headers[key] = header
    return headers
