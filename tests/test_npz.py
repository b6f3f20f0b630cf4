"""Tests of avatarposer.data.npz: array headers read and checked before any .npz member is loaded."""
from __future__ import annotations

import io
import struct
import tracemalloc
import zipfile

import numpy as np
import pytest

from avatarposer.data.amass import AmassFileError, load_amass
from avatarposer.headset.features import TrackerLogError, load_tracker_log
from avatarposer.data.motion import Motion, MotionFileError
from avatarposer.data.npz import MAX_ARRAY_BYTES, MAX_MEMBERS, NpyHeader, read_npz_headers
from avatarposer.geometry.skeleton import MAX_FRAMES, NEUTRAL_REST_JOINTS
from sim_eval.export import ExportFileError, load_npz


def npy_header(shape, descr="<f8") -> bytes:
    """The bytes of a version 1.0 ``.npy`` header declaring ``shape`` and ``descr``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue()


def write_members(path, members: dict[str, bytes], deflate: bool = False):
    """An .npz (zip) with the raw ``members`` (name -> bytes)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def _npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _motion_members(**change) -> dict[str, bytes]:
    arrays = {"poses": np.zeros((4, 22, 3), np.float32), "trans": np.zeros((4, 3), np.float32),
              "rest_joints": NEUTRAL_REST_JOINTS, "fps": np.float64(30.0), "source": np.str_("x")}
    members = {f"{k}.npy": _npy(v) for k, v in arrays.items()}
    return members | {f"{k}.npy": v for k, v in change.items()}


def test_headers_are_read_without_loading(tmp_path):
    path = write_members(tmp_path / "m.npz", _motion_members())
    headers = read_npz_headers(path)
    assert headers["poses"] == NpyHeader((4, 22, 3), np.dtype("<f4"), False)
    assert headers["source"].shape == () and headers["poses"].nbytes == 4 * 22 * 3 * 4
    assert read_npz_headers(write_members(tmp_path / "d.npz", _motion_members(), deflate=True)) == headers
    (tmp_path / "text.npz").write_text("not a zip")
    assert read_npz_headers(tmp_path / "text.npz") == {}  # np.load then names the problem in the reader's words
    np.save(tmp_path / "bare.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"bare\.npy: a single \.npy array, not an \.npz archive"):
        read_npz_headers(tmp_path / "bare.npy")


BOMBS = {  # name: (members changed from a valid motion, message)
    "frames": ({"poses.npy": npy_header((10**7, 22, 3)) + bytes(64)},
               rf"'poses' has 10000000 frames .*over the {MAX_FRAMES} frame cap"),
    "bytes": ({"source.npy": npy_header((), "<U200000000") + bytes(64)},
              r"'source' declares shape .* over the 512 MiB"),
    "wide": ({"trans.npy": npy_header((1000, 10**6)) + bytes(64)},
             r"'trans' declares shape \(1000, 1000000\) <f8 \(7629 MiB\), over the 512 MiB cap"),
    "object": ({"fps.npy": npy_header((1,), "|O") + bytes(16)}, "'fps' is an object array"),
    "negative": ({"fps.npy": npy_header((-5,)) + bytes(16)}, r"'fps': \.npy header declares a negative shape \(-5,\)"),
    "raw": ({"source.npy": b"\x00" * 4096}, r"'source': not a readable \.npy array"),
    "badheader": ({"poses.npy": b"\x93NUMPY\x01\x00\x10\x00{'descr': 5}      \n"},
                  r"'poses': not a readable \.npy array \(ValueError: Header does not contain"),
}


@pytest.mark.parametrize("case", sorted(BOMBS))
def test_declared_huge_or_unsafe_members_are_refused_before_allocating(tmp_path, case):
    change, message = BOMBS[case]
    path = write_members(tmp_path / f"{case}.npz", _motion_members() | change, deflate=True)
    tracemalloc.start()
    try:
        with pytest.raises(MotionFileError, match=rf"{case}\.npz: {message}") as info:
            Motion.load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6 and len(str(info.value)) < 400  # nothing near the declared size was allocated


def test_every_npz_reader_checks_the_headers(tmp_path):
    bomb = npy_header((10**8, 3)) + bytes(64)
    log = write_members(tmp_path / "log.npz", {"positions.npy": bomb, "quaternions.npy": bomb,
                                               "joints.npy": _npy(np.array([15, 20, 21])), "fps.npy": _npy(60.0)})
    with pytest.raises(TrackerLogError, match=r"log\.npz: 'positions' has 100000000 frames"):
        load_tracker_log(log)
    amass = write_members(tmp_path / "a.npz", {"poses.npy": bomb, "trans.npy": bomb,
                                               "mocap_framerate.npy": _npy(120.0)})
    with pytest.raises(AmassFileError, match=r"a\.npz: 'poses' has 100000000 frames"):
        load_amass(amass)
    ref = write_members(tmp_path / "ref.npz", {"qpos.npy": bomb})
    with pytest.raises(ExportFileError, match=r"ref\.npz: 'qpos' has 100000000 frames"):
        load_npz(ref)


def test_a_zip_entry_declaring_a_huge_size_is_refused_before_decompressing(tmp_path):
    path = write_members(tmp_path / "m.npz", _motion_members())
    data = bytearray(path.read_bytes())
    at = data.index(b"PK\x01\x02")  # the first central directory entry: poses
    struct.pack_into("<I", data, at + 24, 0xFFFFFFF0)  # its uncompressed size: 4 GiB
    (tmp_path / "lie.npz").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"lie\.npz: 'poses' unpacks to 4096 MiB, over the 512 MiB cap"):
        read_npz_headers(tmp_path / "lie.npz")


def test_too_many_members_and_total_size_are_capped(tmp_path):
    many = {f"a{i}.npy": _npy(np.zeros(1)) for i in range(MAX_MEMBERS + 1)}
    with pytest.raises(ValueError, match=f"{MAX_MEMBERS + 1} arrays in one .npz"):
        read_npz_headers(write_members(tmp_path / "many.npz", many))
    half = npy_header((MAX_ARRAY_BYTES // 8,)) + bytes(8)
    with pytest.raises(ValueError, match="its arrays declare over 1024 MiB together"):
        read_npz_headers(write_members(tmp_path / "sum.npz", {"a.npy": half, "b.npy": half, "c.npy": half}),
                         max_frames=10**9)
