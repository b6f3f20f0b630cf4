"""Reading pickled data without running code from it.

A pickle names classes and functions that ``pickle.load`` imports and calls: a
crafted file runs whatever it names. Users' files that need pickles (SMPL models
with a sparse ``J_regressor``, PHC motion files) are read through
:class:`RestrictedUnpickler` (:class:`TensorUnpickler` where torch tensors are stored), which resolves only the names in an allow list
(numpy arrays, scipy sparse matrices, plain containers) and refuses the rest with
:class:`UnsafePickleError`.
"""
from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

from ..errors import AvatarPoserError
from .npz import MAX_ARRAY_BYTES, MAX_HEADER_BYTES, read_npy_header

# (module, name) pairs a plain pickle of numpy arrays and containers may name.
NUMPY_NAMES = frozenset({
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("collections", "OrderedDict"),
})
# scipy's sparse matrices, as SMPL model files store J_regressor (module paths old and new).
SPARSE_NAMES = frozenset((module, name) for name in ("csc_matrix", "csr_matrix", "coo_matrix")
                         for module in ("scipy.sparse", f"scipy.sparse._{name[:3]}", f"scipy.sparse.{name[:3]}"))


class UnsafePickleError(AvatarPoserError, pickle.UnpicklingError):
    """A pickle that names a class or function outside the allow list."""


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only ``allowed`` (module, name) pairs."""

    def __init__(self, file, allowed=NUMPY_NAMES):
        super().__init__(file)
        self.allowed = frozenset(allowed)

    def find_class(self, module, name):
        if (module, name) in self.allowed:
            return super().find_class(module, name)
        raise UnsafePickleError(f"refusing to load {module}.{name}: only numpy arrays, sparse matrices and plain "
                                "containers are read from pickles")


def _torch_storage_from_bytes(data: bytes):
    """A pickled torch storage, read by ``torch.load(weights_only=True)``, which runs no code from it."""
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


class TensorUnpickler(RestrictedUnpickler):
    """:class:`RestrictedUnpickler` that also rebuilds CPU torch tensors (as PHC's ``root_trans_offset``).

    A plainly pickled tensor names ``torch._utils._rebuild_tensor_v2`` and
    ``torch.storage._load_from_bytes``; the latter would ``torch.load`` its bytes with
    ``weights_only=False`` and is replaced by a ``weights_only=True`` read.
    """

    def __init__(self, file, allowed=NUMPY_NAMES):
        super().__init__(file, frozenset(allowed) | {("torch._utils", "_rebuild_tensor_v2")})

    def find_class(self, module, name):
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return _torch_storage_from_bytes
        return super().find_class(module, name)


def load_pickle(path: str | Path, allowed=NUMPY_NAMES):
    """The object pickled in file ``path``, through :class:`RestrictedUnpickler`."""
    with open(path, "rb") as f:
        return RestrictedUnpickler(f, allowed).load()


def npz_object_array(path: str | Path, key: str, allowed=NUMPY_NAMES | SPARSE_NAMES) -> np.ndarray:
    """Array ``key`` of an ``.npz`` whose member is an object array (a pickle), read without running code.

    numpy's own loader would unpickle anything in it; this reads the ``.npy``
    member's header (:func:`avatarposer.data.npz.read_npy_header`) and its pickled payload with
    :class:`RestrictedUnpickler`. A member that unpacks to more than ``MAX_ARRAY_BYTES`` is refused
    before it is decompressed.
    """
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(f"{key}.npy")
        if info.file_size > MAX_ARRAY_BYTES + MAX_HEADER_BYTES:
            raise AvatarPoserError(f"{path}: {key!r} unpacks to {info.file_size / 2**20:.0f} MiB, over the "
                                   f"{MAX_ARRAY_BYTES / 2**20:.0f} MiB cap on one array")
        with archive.open(info) as member:
            header = read_npy_header(member, f"{path}: {key!r}")
            if header.dtype != object:
                raise AvatarPoserError(f"{path}: {key!r} is not an object array")
            data = io.BytesIO(member.read(MAX_ARRAY_BYTES + 1))
    return RestrictedUnpickler(data, allowed).load()
