import numpy as np
import pytest
import scipy.sparse

from avatarposer.data.body_model import BodyModelError, body_model_path, load_body_model, skeleton_from_smpl_model
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS, PARENTS

SMPL_PARENTS_24 = (*PARENTS, 20, 21)  # SMPL's 24 joints: the hands hang from the wrists


def fake_model(path, regressor=None, kintree=None, drop=(), weights=True):
    """A tiny SMPL-like model: 2 vertices per joint, placed so joint j = mean of vertices 2j, 2j+1.

    One shape direction scales the body by 10 % per unit beta.
    """
    joints = np.concatenate([NEUTRAL_REST_JOINTS, NEUTRAL_REST_JOINTS[[20, 21]] + [[0.1, 0, 0], [-0.1, 0, 0]]])
    v = np.repeat(joints, 2, axis=0) + np.tile([[0.01, 0, 0], [-0.01, 0, 0]], (24, 1))
    reg = np.zeros((24, 48))
    for j in range(24):
        reg[j, 2 * j: 2 * j + 2] = 0.5
    shapedirs = np.stack([0.1 * v, np.zeros_like(v)], -1)
    kin = np.array([[4294967295, *SMPL_PARENTS_24[1:]], range(24)], dtype=np.uint32)
    data = {"v_template": v, "shapedirs": shapedirs, "J_regressor": reg if regressor is None else regressor,
            "kintree_table": kin if kintree is None else kintree, "f": np.array([[0, 1, 2]])}
    if weights:
        data["weights"] = np.kron(np.eye(24), np.ones((2, 1)))
    np.savez(path, **{k: x for k, x in data.items() if k not in drop})
    return path


def test_skeleton_is_the_regressed_shaped_rest_joints(tmp_path):
    model = load_body_model(fake_model(tmp_path / "m.npz"))
    np.testing.assert_allclose(model.skeleton().rest_joints, NEUTRAL_REST_JOINTS, atol=1e-12)
    np.testing.assert_allclose(model.skeleton([1.0]).rest_joints, 1.1 * NEUTRAL_REST_JOINTS, atol=1e-12)
    # betas longer than the model's shape space are cut, as AMASS's 16 betas are for a 10-beta model
    np.testing.assert_allclose(model.skeleton(np.r_[0.5, np.zeros(15)]).rest_joints, 1.05 * NEUTRAL_REST_JOINTS)
    assert model.num_betas == 2 and model.vertices().shape == (48, 3) and model.joints().shape == (24, 3)
    assert model.parents[0] == -1 and tuple(model.parents) == (-1, *SMPL_PARENTS_24[1:])


def test_skeleton_from_smpl_model_uses_the_body_model(tmp_path):
    skel = skeleton_from_smpl_model(fake_model(tmp_path / "m.npz"), betas=[2.0])
    np.testing.assert_allclose(skel.rest_joints, 1.2 * NEUTRAL_REST_JOINTS, atol=1e-12)


def test_sparse_pickled_regressor_is_read(tmp_path):
    dense = load_body_model(fake_model(tmp_path / "d.npz")).J_regressor
    sparse = load_body_model(fake_model(tmp_path / "s.npz", regressor=scipy.sparse.csc_matrix(dense)))
    np.testing.assert_array_equal(sparse.J_regressor, dense)


def test_hand_weights_fold_into_the_wrists(tmp_path):
    model = load_body_model(fake_model(tmp_path / "m.npz"))
    w22 = model.skin_weights_22()
    assert w22.shape == (48, 22)
    np.testing.assert_allclose(w22.sum(1), 1.0)
    assert w22[44, 20] == 1.0 and w22[46, 21] == 1.0  # vertices of joints 22 and 23


def test_missing_weights_is_a_clear_error(tmp_path):
    model = load_body_model(fake_model(tmp_path / "m.npz", weights=False))
    assert model.weights is None
    with pytest.raises(BodyModelError, match="no skinning 'weights'"):
        model.skin_weights_22()


def test_missing_keys_are_named(tmp_path):
    path = fake_model(tmp_path / "m.npz", drop=("J_regressor", "kintree_table"))
    with pytest.raises(BodyModelError, match=r"m\.npz.*missing keys \['J_regressor', 'kintree_table'\]"):
        load_body_model(path)


def test_wrong_tree_is_rejected_naming_the_joint(tmp_path):
    kin = np.array([[-1, *SMPL_PARENTS_24[1:]], range(24)])
    kin[0, 15] = 9  # head hung from spine3 instead of the neck
    with pytest.raises(BodyModelError, match=r"head \(parent 9, expected 12\)"):
        load_body_model(fake_model(tmp_path / "m.npz", kintree=kin))


def test_bad_files(tmp_path):
    with pytest.raises(BodyModelError, match="no such body model file"):
        load_body_model(tmp_path / "absent.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(BodyModelError, match="cannot read"):
        load_body_model(tmp_path / "junk.npz")
    with pytest.raises(BodyModelError, match="J_regressor must have shape"):
        load_body_model(fake_model(tmp_path / "r.npz", regressor=np.zeros((24, 7))))
    model = dict(np.load(fake_model(tmp_path / "good.npz")))
    kin_cycle = model["kintree_table"].copy()
    kin_cycle[0, 22] = 23  # joint 22 hangs from 23: a loop that skin_weights_22 would never leave
    for change, message in (({"kintree_table": kin_cycle}, r"kintree_table: every joint's parent must come before it, not joint\(s\) \[22\] \(parents \[23\]\)"),
                            ({"kintree_table": kin_cycle.astype(str)}, "key 'kintree_table' must hold integer indices"),
                            ({"v_template": model["v_template"].astype("U6")}, "key 'v_template' must hold real numbers"),
                            ({"shapedirs": model["shapedirs"] + 1j}, "key 'shapedirs' must hold real numbers"),
                            ({"v_template": model["v_template"] * 1000}, "v_template beyond 10 m"),
                            ({"J_regressor": model["J_regressor"] * 1e3}, r"J_regressor @ v_template \(the rest joints\)"),
                            ({"f": np.array([[0, 1, 99]])}, r"f must be \(F, 3\) vertex indices in \[0, 48\)"),
                            ({"weights": np.full_like(model["weights"], np.nan)}, "weights contains NaN")):
        np.savez(tmp_path / "bad.npz", **(model | change))
        with pytest.raises(BodyModelError, match=r"bad\.npz: " + message):
            load_body_model(tmp_path / "bad.npz")
    good = load_body_model(tmp_path / "good.npz")
    for betas in ([1e300], [np.nan]):
        with pytest.raises(BodyModelError, match=r"good\.npz: betas"):
            good.skeleton(betas)


def test_body_model_path_layout(tmp_path):
    fake_model((tmp_path / "female").mkdir() or tmp_path / "female" / "model.npz")
    assert body_model_path(tmp_path, "Female") == tmp_path / "female" / "model.npz"
    with pytest.raises(BodyModelError, match="no body model for gender 'male'"):
        body_model_path(tmp_path, "male")
    with pytest.raises(BodyModelError, match="unknown gender"):
        body_model_path(tmp_path, "robot")


def test_a_crafted_object_array_runs_nothing(tmp_path):
    import os

    class Trap:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    path = fake_model(tmp_path / "m.npz")
    with np.load(path) as f:
        arrays = dict(f)
    arrays["J_regressor"] = np.array(Trap(), dtype=object)
    np.savez(path, **arrays)
    with pytest.raises(BodyModelError, match=r"'J_regressor': refusing to load posix.system"):
        load_body_model(path)
    assert not (tmp_path / "pwned").exists()


def test_a_model_or_shape_that_is_no_body_is_refused(tmp_path):
    model = dict(np.load(fake_model(tmp_path / "good.npz")))
    for change, message in (({"v_template": model["v_template"] * [1, -1, 1]}, "rest skeleton is not upright"),
                            ({"v_template": np.zeros_like(model["v_template"])}, "rest skeleton is degenerate"),
                            ({"v_template": model["v_template"] * 6}, r"rest skeleton is 9\.08 m tall")):
        np.savez(tmp_path / "bad.npz", **(model | change))
        with pytest.raises(BodyModelError, match=r"^" + str(tmp_path / "bad.npz") + r": the mean shape .*" + message):
            load_body_model(tmp_path / "bad.npz")
    good = load_body_model(tmp_path / "good.npz")
    with pytest.raises(BodyModelError, match=r"good\.npz: betas \[50\.0\]: rest skeleton is 9\.08 m tall"):
        good.skeleton([50.0])  # 6x the mean shape
    with pytest.raises(BodyModelError, match=r"good\.npz: betas \[-20\.0\]: rest skeleton is not upright"):
        good.skeleton([-20.0])  # the shape direction turned the body inside out
    assert 0.5 < good.skeleton([-5.0]).height < 1.0  # a small body is still a body
