import numpy as np
import pytest
import torch

from avatarposer.evaluate import baselines
from avatarposer.headset.features import TrackerSignals
from avatarposer.geometry.rotations import matrix_to_rot6d_np
from avatarposer.geometry.skeleton import Skeleton
from avatarposer.data.synthetic import synthetic_motion


@pytest.fixture(scope="module")
def walk():
    return synthetic_motion("walk", seconds=1.0, seed=0)


@pytest.fixture(scope="module")
def reach():
    return synthetic_motion("reach", seconds=1.0, seed=1)


def test_pure_ik_meets_the_trackers(walk):
    signals = TrackerSignals.from_motion(walk)
    pred = baselines.PureIK().fit([walk]).predict_motion(signals, walk.rest_joints, ik="none")
    assert pred.poses.shape == walk.poses.shape and pred.fps == walk.fps
    pos, rot = pred.forward_kinematics()
    np.testing.assert_allclose(pos[:, 15], signals.positions[:, 0], atol=1e-9)
    arm = Skeleton(walk.rest_joints).bone_lengths[[18, 20]].sum()  # left upper arm + forearm
    in_reach = np.linalg.norm(signals.positions[:, 1] - pos[:, 16], axis=-1) < 0.999 * arm
    assert in_reach.sum() > 10
    np.testing.assert_allclose(pos[in_reach, 20], signals.positions[in_reach, 1], atol=1e-6)
    np.testing.assert_allclose(rot[:, [15, 20, 21]], signals.rotations, atol=1e-9)
    legs = pred.poses[:, [1, 2, 4, 5, 7, 8, 10, 11]]
    assert np.abs(legs).max() < 1e-9  # standing default legs
    elbow_bend = np.linalg.norm(pred.poses[:, 18], axis=-1)
    assert (elbow_bend > 0.01).all()


def test_pure_ik_leans_for_a_low_head(walk):
    ik = baselines.PureIK().fit([walk])
    signals = TrackerSignals.from_motion(walk)
    low = TrackerSignals(signals.rotations, signals.positions - [0, 0, 0.3], signals.joints, signals.fps)
    lean = np.linalg.norm(ik.predict_motion(low, walk.rest_joints, ik="none").poses[:, 3], axis=-1)
    assert (lean > np.linalg.norm(ik.predict_motion(signals, walk.rest_joints, ik="none").poses[:, 3], axis=-1)).all()


def test_nearest_neighbour_returns_the_training_pose(walk, reach):
    knn = baselines.NearestNeighbour(baselines.NearestNeighbourConfig(k=1, stride=1)).fit([walk, reach])
    signals = TrackerSignals.from_motion(reach)
    pred = knn.predict_motion(signals, reach.rest_joints, ik="none")
    np.testing.assert_allclose(pred.local_rotmats(), reach.local_rotmats(), atol=1e-5)
    np.testing.assert_allclose(pred.trans, reach.trans, atol=1e-5)


def test_nearest_neighbour_averages_k_and_caps_frames(walk, reach):
    knn = baselines.NearestNeighbour(baselines.NearestNeighbourConfig(k=3, max_train_frames=50)).fit([walk, reach])
    assert knn._tree.n == 50
    signals = TrackerSignals.from_motion(walk)
    assert knn.features(signals).shape == (walk.num_frames, 1 + 18 + 6 + 9 * 2)
    pred = knn.predict_motion(signals, walk.rest_joints, ik="fast")
    assert pred.poses.shape == walk.poses.shape
    pos, _ = pred.forward_kinematics()
    np.testing.assert_allclose(pos[:, 15], signals.positions[:, 0], atol=1e-9)  # the head on its tracker
    assert np.median(np.linalg.norm(pos[:, [20, 21]] - signals.positions[:, 1:], axis=-1)) < 1e-3  # IK: the wrists
    with pytest.raises(ValueError, match="call fit"):
        baselines.NearestNeighbour().predict_motion(signals, walk.rest_joints)


def _rot6d_error(model, motions) -> float:
    """Mean |6D rotation difference| of ``model``'s prediction from each motion's own trackers."""
    errors = []
    for m in motions:
        pred = model.predict_motion(TrackerSignals.from_motion(m), m.rest_joints, ik="none")
        errors.append(np.abs(matrix_to_rot6d_np(pred.local_rotmats()) - matrix_to_rot6d_np(m.local_rotmats())).mean())
    return float(np.mean(errors))


def test_gru_fit_predict_save_load(walk, reach, tmp_path):
    config = baselines.GRUConfig(hidden=16, layers=1, window=20, batch=4, lr=1e-2)
    gru = baselines.GRUBaseline(config)
    untrained = _rot6d_error(gru, [walk, reach])
    gru.fit([walk, reach], steps=20)
    assert gru.steps == 20
    assert _rot6d_error(gru, [walk, reach]) < 0.8 * untrained  # it learnt the training clips
    again = baselines.GRUBaseline(config).fit([walk, reach], steps=20)  # a step budget is reproducible
    for (name, a), b in zip(gru.net.state_dict().items(), again.net.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="steps must be at least 1, got 0"):
        baselines.GRUBaseline(config).fit([walk], steps=0)
    signals = TrackerSignals.from_motion(reach)
    pred = gru.predict_motion(signals, reach.rest_joints, ik="none")
    assert pred.poses.shape == reach.poses.shape
    pos, _ = pred.forward_kinematics()
    np.testing.assert_allclose(pos[:, 15], signals.positions[:, 0], atol=1e-6)
    # causal: the first half does not depend on the second
    half = TrackerSignals(signals.rotations[:30], signals.positions[:30], signals.joints, signals.fps)
    np.testing.assert_allclose(gru.predict_motion(half, reach.rest_joints, ik="none").poses, pred.poses[:30], atol=1e-5)
    loaded = baselines.GRUBaseline.load(gru.save(tmp_path / "gru.pt"))
    np.testing.assert_allclose(loaded.predict_motion(signals, reach.rest_joints, ik="none").poses, pred.poses)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt: not a GRU baseline file"):
        baselines.GRUBaseline.load(tmp_path / "bad.pt")


def test_bad_ik_and_missing_tracker(walk):
    signals = TrackerSignals.from_motion(walk)
    with pytest.raises(ValueError, match="ik must be one of"):
        baselines.PureIK().predict_motion(signals, walk.rest_joints, ik="magic")
    head_only = TrackerSignals(signals.rotations[:, :1], signals.positions[:, :1], (15,), signals.fps)
    with pytest.raises(ValueError, match="lack SMPL joint 20"):
        baselines.PureIK().predict_motion(head_only, walk.rest_joints)


def test_gru_load_never_runs_code_from_a_crafted_file(tmp_path):
    import os
    import pickle

    class Trap:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    torch.save({"config": {}, "trap": Trap()}, tmp_path / "trap.pt", pickle_module=pickle)
    with pytest.raises(ValueError, match="not a GRU baseline file"):
        baselines.GRUBaseline.load(tmp_path / "trap.pt")
    assert not (tmp_path / "pwned").exists()
