import warnings

import numpy as np
import pytest

from avatarposer.data.amass import (AmassFileError, cross_dataset_split, is_amass_file, load_amass, read_split_list,
                                    subset_files)
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS, PARENTS


def write_amass(path, frames=5, width=156, fps_key="mocap_framerate", fps=120.0, gender=np.array("female"),
                betas=np.r_[1.0, np.zeros(15)], seed=0, **drop):
    rng = np.random.default_rng(seed)
    data = {"poses": rng.normal(0, 0.3, (frames, width)), "trans": np.cumsum(rng.normal(0, 0.01, (frames, 3)), 0),
            "betas": betas, "gender": gender, fps_key: np.array(fps), "dmpls": np.zeros((frames, 8))}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **{k: v for k, v in data.items() if k not in drop})
    return path


def write_smplh(model_dir, gender="female"):
    """Tiny SMPL-H-like model: vertex j is joint j (identity regressor), one shape dir scaling by 10 %."""
    v = np.concatenate([NEUTRAL_REST_JOINTS, np.zeros((30, 3))])
    kin = np.array([[4294967295, *PARENTS[1:], *([20] * 15), *([21] * 15)], range(52)], dtype=np.uint32)
    path = model_dir / gender / "model.npz"
    path.parent.mkdir(parents=True)
    np.savez(path, v_template=v, shapedirs=0.1 * v[:, :, None], J_regressor=np.eye(52), kintree_table=kin)


@pytest.mark.parametrize("width,fps_key", [(156, "mocap_framerate"), (165, "mocap_frame_rate"), (72, "mocap_framerate")])
def test_first_22_joints_and_frame_rate(tmp_path, width, fps_key):
    path = write_amass(tmp_path / "a_poses.npz", width=width, fps_key=fps_key)
    raw = np.load(path)
    with pytest.warns(UserWarning, match="neutral mean-shape skeleton"):
        motion = load_amass(path)
    np.testing.assert_array_equal(motion.poses.reshape(5, 66), raw["poses"][:, :66])
    np.testing.assert_array_equal(motion.trans, raw["trans"])
    assert motion.fps == 120.0 and motion.source == str(path)
    np.testing.assert_array_equal(motion.rest_joints, NEUTRAL_REST_JOINTS)


def test_subject_skeleton_from_body_model_and_pelvis_semantics(tmp_path):
    write_smplh(tmp_path / "smplh", "female")
    path = write_amass(tmp_path / "a_poses.npz", gender=np.array(b"female"))  # bytes, as older AMASS files
    motion = load_amass(path, tmp_path / "smplh")
    np.testing.assert_allclose(motion.rest_joints, 1.1 * NEUTRAL_REST_JOINTS)  # betas[0] = 1
    pos, _ = motion.forward_kinematics()
    np.testing.assert_allclose(pos[:, 0], motion.rest_joints[0] + motion.trans)  # SMPL root rotates about J_0


def test_missing_gender_model_is_reported(tmp_path):
    write_smplh(tmp_path / "smplh", "female")
    with pytest.raises(AmassFileError, match=r"a_poses\.npz: .*no body model for gender 'male'"):
        load_amass(write_amass(tmp_path / "a_poses.npz", gender=np.array("male")), tmp_path / "smplh")


def test_bad_amass_files(tmp_path):
    np.savez(tmp_path / "shape.npz", betas=np.zeros(16), gender=np.array("male"))
    with pytest.raises(AmassFileError, match="body shape file"):
        load_amass(tmp_path / "shape.npz")
    with pytest.raises(AmassFileError, match=r"missing keys \['trans'\]"):
        load_amass(write_amass(tmp_path / "nt.npz", trans=True))
    with pytest.raises(AmassFileError, match=r"missing keys \['mocap_framerate or mocap_frame_rate'\]"):
        load_amass(write_amass(tmp_path / "nf.npz", mocap_framerate=True))
    with pytest.raises(AmassFileError, match=r"poses must have shape \(T, 72\|156\|165\)"):
        load_amass(write_amass(tmp_path / "w.npz", width=100))
    (tmp_path / "cut.npz").write_bytes(write_amass(tmp_path / "ok.npz").read_bytes()[:200])
    with pytest.raises(AmassFileError, match="cannot read"):
        load_amass(tmp_path / "cut.npz")
    with pytest.raises(AmassFileError, match="no such AMASS file"):
        load_amass(tmp_path / "absent.npz")
    rng = np.random.default_rng(0)
    base = {"poses": rng.normal(0, 0.3, (3, 156)), "trans": np.zeros((3, 3)), "mocap_framerate": np.array(120.0),
            "betas": np.zeros(16), "gender": np.array("female")}
    for change, message in (({"mocap_framerate": np.array([120.0, 60.0])},
                             r"mocap_framerate must be a single number, got shape \(2,\)"),
                            ({"poses": base["poses"].astype("U5")}, r"poses must hold real numbers, got dtypes \{'poses': '<U5'\}"),
                            ({"gender": np.array(["male", "female"])}, "gender must be a single string"),
                            ({"poses": base["poses"] * 1e300}, "poses beyond 1000 rad"),
                            ({"trans": np.full((3, 3), 1e30)}, "trans beyond 1000 m")):
        np.savez(tmp_path / "bad.npz", **(base | change))
        with pytest.raises(AmassFileError, match=r"bad\.npz: " + message), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # the neutral skeleton, for checks after it
            load_amass(tmp_path / "bad.npz")
    write_smplh(tmp_path / "smplh", "female")
    np.savez(tmp_path / "huge_betas.npz", **(base | {"betas": np.full(16, 1e300)}))
    with pytest.raises(AmassFileError, match=r"huge_betas\.npz: .*betas .* beyond 10 m"):
        load_amass(tmp_path / "huge_betas.npz", tmp_path / "smplh")
    assert is_amass_file(tmp_path / "ok.npz") and not is_amass_file(tmp_path / "shape.npz")


def test_read_split_list_resolves_relative_and_foreign_paths(tmp_path):
    root = tmp_path / "amass"
    a = write_amass(root / "CMU" / "01" / "01_01_poses.npz")
    b = write_amass(root / "MPI_HDM05" / "bk" / "x_poses.npz")
    split = tmp_path / "test_split.txt"
    split.write_text("# protocol 1\n\nCMU/01/01_01_poses.npz\n"
                     "/local/home/someone/Datasets/amass/MPI_HDM05/bk/x_poses.npz  # from another machine\n"
                     "/elsewhere/CMU/99/missing_poses.npz\n")
    paths = read_split_list(split, root)
    assert paths[:2] == [a, b]
    assert str(paths[2]) == "/elsewhere/CMU/99/missing_poses.npz"  # kept, so the caller reports it
    assert read_split_list(split)[0] == tmp_path / "CMU/01/01_01_poses.npz"  # relative to the list's folder
    with pytest.raises(FileNotFoundError, match="no such split list"):
        read_split_list(tmp_path / "nope.txt")


def test_cross_dataset_split(tmp_path):
    for sub in ("CMU", "BioMotionLab_NTroje", "MPI_HDM05"):
        write_amass(tmp_path / sub / "s1" / "a_poses.npz")
        np.savez(tmp_path / sub / "s1" / "shape.npz", betas=np.zeros(16))
    train, test = cross_dataset_split(tmp_path, ["CMU", "BioMotionLab_NTroje"], ["MPI_HDM05"])
    assert [p.parts[-3] for p in train] == ["CMU", "BioMotionLab_NTroje"]
    assert test == subset_files(tmp_path, "MPI_HDM05") == [tmp_path / "MPI_HDM05/s1/a_poses.npz"]
    with pytest.raises(ValueError, match=r"\['CMU'\] are both train and test"):
        cross_dataset_split(tmp_path, ["CMU"], ["CMU"])
    with pytest.raises(FileNotFoundError, match="no such AMASS subset"):
        subset_files(tmp_path, "KIT")


def _declared(path, shapes: dict, payload: bytes = bytes(64)):
    """An AMASS-like .npz whose members declare ``shapes`` (name -> (shape, descr)) over a tiny payload."""
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, (shape, descr) in shapes.items():
            buf = io.BytesIO()
            np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
            z.writestr(f"{name}.npy", buf.getvalue() + payload)
    return path


@pytest.mark.parametrize("shapes,message", [
    ({"poses": ((1_000_000, 156), "<f8")}, r"'poses' declares shape \(1000000, 156\) <f8 \(1190 MiB\), over the 512"),
    ({"poses": ((500_000, 156), "<f4")}, r"poses of shape \(500000, 156\) hold 26000000 frames x joints, over the "
                                         r"10000000 cap"),
    ({"poses": ((3, 156), "<f8"), "betas": ((10**6,), "<f8")}, "betas declares 8000000 bytes"),
    ({"poses": ((3, 156), "<f8"), "gender": ((), "<U100000")}, "gender declares 400000 bytes"),
], ids=["1e6-frames", "joint-frames", "betas", "gender"])
def test_sizes_are_refused_from_the_headers_before_loading(tmp_path, shapes, message):
    import tracemalloc

    shapes = {"trans": ((3, 3), "<f8"), "mocap_framerate": ((), "<f8"), **shapes}
    path = _declared(tmp_path / "big.npz", shapes)
    tracemalloc.start()
    try:
        with pytest.raises(AmassFileError, match=r"big\.npz: " + message):
            load_amass(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6  # nothing near the declared size was allocated
