"""Tests of avatarposer.data.safe_pickle: arrays and containers load, anything that could run code is refused."""
from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import scipy.sparse

from avatarposer.data.safe_pickle import UnsafePickleError, load_pickle, npz_object_array


def test_arrays_and_containers_round_trip(tmp_path):
    data = {"clip": {"pose_aa": np.arange(6.0).reshape(2, 3), "fps": 30.0, "name": "x", "n": np.int64(3)}}
    with open(tmp_path / "a.pkl", "wb") as f:
        pickle.dump(data, f, protocol=4)
    loaded = load_pickle(tmp_path / "a.pkl")
    np.testing.assert_array_equal(loaded["clip"]["pose_aa"], data["clip"]["pose_aa"])
    assert loaded["clip"]["fps"] == 30.0 and loaded["clip"]["n"] == 3


def test_a_named_function_is_refused_and_never_called(tmp_path):
    class Trap:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    with open(tmp_path / "t.pkl", "wb") as f:
        pickle.dump([Trap()], f)
    with pytest.raises(UnsafePickleError, match="refusing to load posix.system"):
        load_pickle(tmp_path / "t.pkl")
    assert not (tmp_path / "pwned").exists()


def test_sparse_object_arrays_of_an_npz_are_read_and_others_refused(tmp_path):
    dense = np.eye(4)
    np.savez(tmp_path / "m.npz", J=np.array(scipy.sparse.csc_matrix(dense), dtype=object), plain=dense)
    np.testing.assert_array_equal(npz_object_array(tmp_path / "m.npz", "J").item().toarray(), dense)
    with pytest.raises(ValueError, match="not an object array"):
        npz_object_array(tmp_path / "m.npz", "plain")
    np.savez(tmp_path / "bad.npz", J=np.array([print], dtype=object))
    with pytest.raises(UnsafePickleError, match="builtins.print"):
        npz_object_array(tmp_path / "bad.npz", "J")


def test_an_object_member_declaring_a_huge_size_is_refused_before_it_is_read(tmp_path):
    import struct

    np.savez(tmp_path / "m.npz", J=np.array([scipy.sparse.eye(3, format="csc")], dtype=object))
    assert npz_object_array(tmp_path / "m.npz", "J").shape == (1,)
    data = bytearray((tmp_path / "m.npz").read_bytes())
    struct.pack_into("<I", data, data.index(b"PK\x01\x02") + 24, 0xFFFFFFF0)  # central directory: 4 GiB unpacked
    (tmp_path / "lie.npz").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"lie\.npz: 'J' unpacks to 4096 MiB, over the 512 MiB cap"):
        npz_object_array(tmp_path / "lie.npz", "J")
