import json
import time

import numpy as np
import pytest
import torch

from avatarposer.evaluate import runner as evaluate
from avatarposer.evaluate.baselines import GRUBaseline, PureIK
from avatarposer.cli import main
from avatarposer.evaluate.metrics import aggregate
from avatarposer.data.motion import Motion
from avatarposer.data.synthetic import synthetic_motion


class _GroundTruthPredictor:
    """Returns the ground truth it was built with: every error must be 0."""

    def __init__(self, motions, seconds: float = 0.0):
        self.by_head = {m.num_frames: m for m in motions}
        self.seconds = seconds  # wall time each prediction takes

    def predict_motion(self, signals, rest_joints, ik="fast"):
        time.sleep(self.seconds)
        return self.by_head[len(signals.positions)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    kinds = ["walk", "reach", "turn", "crouch"]
    for i, kind in enumerate(kinds):
        synthetic_motion(kind, seconds=1.0 + 0.25 * i, seed=i).save(root / "motions" / f"{kind}.npz")
    (root / "train.txt").write_text("motions/walk.npz\nmotions/turn.npz\n")
    (root / "test.txt").write_text("motions/reach.npz\nmotions/crouch.npz\n")
    return root


def test_motion_files_from_dataset_folder_and_files(dataset, tmp_path):
    assert [f.name for f in evaluate.motion_files([dataset])] == ["reach.npz", "crouch.npz"]
    assert [f.name for f in evaluate.motion_files([dataset], split="train")] == ["walk.npz", "turn.npz"]
    assert [f.name for f in evaluate.motion_files([dataset / "motions"])] == ["crouch.npz", "reach.npz", "turn.npz", "walk.npz"]
    with pytest.raises(FileNotFoundError, match="neither a dataset folder"):
        evaluate.motion_files([tmp_path])
    with pytest.raises(FileNotFoundError, match="no such file"):
        evaluate.motion_files([tmp_path / "missing.npz"])


def test_evaluate_perfect_predictor_scores_zero(dataset):
    motions = evaluate.load_motions(evaluate.motion_files([dataset]))
    delay = 0.05  # [s] per sequence
    results = evaluate.evaluate(_GroundTruthPredictor([m for _, m in motions], delay), motions, ik="none")
    assert [r.name for r in results] == ["reach", "crouch"]
    for r, (_, gt) in zip(results, motions):
        assert r.metrics["mpjpe"] == pytest.approx(0.0, abs=1e-9)
        assert r.metrics["mpjre"] == pytest.approx(0.0, abs=1e-9)
        assert r.metrics["ms_per_frame"] >= 1000.0 * delay / gt.num_frames  # the prediction's wall time per frame


def test_evaluate_resamples_to_60_fps(dataset, tmp_path):
    slow = synthetic_motion("walk", seconds=1.0, fps=30.0, seed=3).save(tmp_path / "slow.npz")
    ((name, motion),) = evaluate.load_motions([slow])
    assert name == "slow" and motion.fps == 60.0 and motion.num_frames == 59


def test_predictor_with_wrong_frame_count_is_reported(dataset):
    motions = evaluate.load_motions(evaluate.motion_files([dataset]))

    class Short:
        def predict_motion(self, signals, rest_joints, ik="fast"):
            return motions[0][1].slice(0, 5)

    with pytest.raises(ValueError, match="reach: the predictor returned 5 frames"):
        evaluate.evaluate(Short(), motions[:1])


def test_ik_comparison_rows(dataset):
    motions = evaluate.load_motions(evaluate.motion_files([dataset]))[:1]
    rows = evaluate.ik_comparison(PureIK(), motions, methods=("none", "fast"))
    assert list(rows) == ["ik=none", "ik=fast"]
    assert rows["ik=none"]["hand_pe"] < 0.5  # pure IK reaches the wrists itself
    assert rows["ik=fast"]["ms_per_frame"] > 0


def test_cli_baselines_end_to_end(dataset, tmp_path):
    out = tmp_path / "out"
    rc = main(["eval", "--baselines", "pure-ik", "knn", "--train-data", str(dataset), "--data", str(dataset),
               "--ik", "none", "--json", str(out / "r.json"), "--table", str(out / "r.md"),
               "--save-predictions", str(out / "pred")])
    assert rc == 0
    result = json.loads((out / "r.json").read_text())
    assert set(result["summary"]) == {"Pure IK", "Nearest neighbour", "Ground truth"}
    assert result["summary"]["Pure IK"]["sequences"] == 2
    assert len(result["sequences"]["Nearest neighbour"]) == 2
    assert result["summary"]["Ground truth"]["jitter"] > 0
    table = (out / "r.md").read_text()
    assert table.startswith("| Method | MPJRE [deg] | MPJPE [cm]") and "| Pure IK |" in table
    pred = Motion.load(out / "pred" / "Pure_IK" / "crouch.npz")
    gt = Motion.load(dataset / "motions" / "crouch.npz")
    assert pred.num_frames == gt.num_frames and "Pure IK" in pred.source
    pos, _ = pred.forward_kinematics()
    gt_pos, _ = gt.forward_kinematics()
    np.testing.assert_allclose(pos[:, 15], gt_pos[:, 15], atol=1e-5)  # the head follows the tracker


def test_cli_checkpoint(dataset, tmp_path):
    from avatarposer.learn.networks import build_model
    from avatarposer.learn.checkpoint import save_weights

    torch.manual_seed(0)
    ckpt = save_weights(build_model("default", embed_dim=16, num_layers=1, num_heads=2), tmp_path / "tiny.pt")
    rc = main(["eval", "--checkpoint", str(ckpt), "--data", str(dataset / "motions" / "reach.npz"),
               "--json", str(tmp_path / "r.json"), "--save-predictions", str(tmp_path / "pred"), "--compare-ik"])
    assert rc == 0
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["config"]["inputs"] == 3
    assert set(result["ik_comparison"]) == {"tiny ik=none", "tiny ik=fast", "tiny ik=adam"}
    assert result["ik_comparison"]["tiny ik=fast"]["hand_pe"] < result["ik_comparison"]["tiny ik=none"]["hand_pe"]
    assert (tmp_path / "pred" / "reach.npz").is_file()


def test_cli_errors_are_one_line(dataset, capsys):
    assert main(["eval", "--data", str(dataset)]) == 2
    assert "nothing to evaluate" in capsys.readouterr().err
    assert main(["eval", "--baselines", "knn", "--data", str(dataset)]) == 2
    assert "--train-data" in capsys.readouterr().err


def test_physics_columns(dataset):
    from sim_eval.metrics import plausibility_metrics

    motions = evaluate.load_motions(evaluate.motion_files([dataset]))[:1]
    results = {"Pure IK": evaluate.evaluate(PureIK(), motions, ik="none", plausibility=plausibility_metrics)}
    rows, table = evaluate.report(results, evaluate.ground_truth_row(motions, plausibility_metrics), physics=True)
    for key in evaluate.PHYSICS_COLUMNS:
        assert key in rows["Pure IK"] and key in rows["Ground truth"]
        assert key in table.splitlines()[0]
    assert rows["Ground truth"]["penetration_mean_cm"] < 1.0  # synthetic clips stand on the floor


def test_frame_zero_is_not_scored(dataset):
    motions = evaluate.load_motions(evaluate.motion_files([dataset]))[:1]
    gt = motions[0][1]

    class WrongFirstFrame:
        def predict_motion(self, signals, rest_joints, ik="fast"):
            trans = gt.trans.copy()
            trans[0] += 1.0
            return Motion(gt.poses, trans, gt.rest_joints, gt.fps)

    (result,) = evaluate.evaluate(WrongFirstFrame(), motions)
    assert result.metrics["mpjpe"] == pytest.approx(0.0, abs=1e-9)


def test_cli_gru_save_and_load(dataset, tmp_path):
    gru = tmp_path / "gru.pt"
    assert main(["eval", "--baselines", "gru", "--gru-steps", "3", "--save-gru", str(gru), "--train-data",
                 str(dataset), "--data", str(dataset), "--ik", "none", "--json", str(tmp_path / "a.json")]) == 0
    assert GRUBaseline.load(gru).steps == 3  # the step budget, not the clock, ended training
    assert main(["eval", "--baselines", "gru", "--load-gru", str(gru), "--data", str(dataset), "--ik", "none",
                 "--json", str(tmp_path / "b.json")]) == 0  # no training data needed
    a, b = (json.loads((tmp_path / f"{n}.json").read_text())["summary"]["GRU"] for n in "ab")
    assert a["mpjpe"] == pytest.approx(b["mpjpe"])
    with pytest.raises(SystemExit):  # one GRU budget: steps or minutes
        main(["eval", "--baselines", "gru", "--gru-minutes", "1", "--gru-steps", "3", "--data", str(dataset)])


@pytest.fixture(scope="module")
def bandai_like(tmp_path_factory):
    """Clips named like Bandai Namco's: three contents in test.txt (two walks of different lengths), one in
    test_seen.txt, one in train.txt."""
    root = tmp_path_factory.mktemp("bandai_like")
    clips = {"walk_normal_001": ("walk", 1.0, "test"), "walk_active_002": ("walk", 1.5, "test"),
             "walk-turn-left_normal_001": ("turn", 1.25, "test"),
             "raise-up-right-hand_normal_001": ("reach", 1.0, "test"),
             "wave-both-hands_normal_001": ("crouch", 1.0, "test_seen"), "run_normal_001": ("walk", 1.0, "train")}
    lists = {"train": [], "test": [], "test_seen": []}
    for seed, (name, (kind, seconds, split)) in enumerate(clips.items()):
        synthetic_motion(kind, seconds=seconds, seed=seed).save(root / "motions" / f"dataset-2_{name}.npz")
        lists[split].append(f"motions/dataset-2_{name}.npz")
    for split, names in lists.items():
        (root / f"{split}.txt").write_text("".join(f"{n}\n" for n in names))
    return root


def test_per_content_rows_and_the_overall_mean(bandai_like):
    motions = evaluate.load_motions(evaluate.motion_files([bandai_like]))
    results = evaluate.evaluate(PureIK(), motions, ik="none")
    rows = evaluate.per_content(results)
    assert list(rows) == ["raise-up-right-hand", "walk", "walk-turn-left"]
    assert [rows[c]["sequences"] for c in rows] == [1, 2, 1]
    frames = {name: m.num_frames - evaluate.FIRST_SCORED_FRAME for name, m in motions}
    assert rows["walk"]["frames"] == frames["dataset-2_walk_normal_001"] + frames["dataset-2_walk_active_002"] == 148
    lower = [rows[c]["lower_pe"] for c in rows]
    assert len({round(v, 6) for v in lower}) == 3 and min(lower) > 0  # the legs' error depends on the motion
    assert rows["walk"]["mpjpe"] == pytest.approx(np.mean([r.metrics["mpjpe"] for r in results if "_walk_" in r.name]))
    overall = aggregate([r.metrics for r in results])
    weights = np.array([rows[c]["sequences"] for c in rows])
    for key in ("mpjpe", "mpjre", "lower_pe", "hand_pe", "jitter", "ms_per_frame"):
        weighted = np.average([rows[c][key] for c in rows], weights=weights)
        assert overall[key] == pytest.approx(weighted, rel=1e-12), key  # every sequence weighs the same


def test_cli_per_content_table_json_and_split(bandai_like, tmp_path, capsys):
    data = ["--baselines", "pure-ik", "--train-data", str(bandai_like), "--data", str(bandai_like), "--ik", "none"]
    assert main(["eval", *data, "--json", str(tmp_path / "r.json")]) == 0
    printed = capsys.readouterr().out
    overall, per_content = printed.split("\nPer content, Pure IK:\n\n")
    assert overall.startswith("| Method |") and "| Ground truth |" in overall
    header, _, *lines = per_content.splitlines()
    assert header.startswith("| Content | MPJRE [deg]") and "| sequences | frames |" in header
    assert [line.split(" | ")[0] for line in lines] == ["| raise-up-right-hand", "| walk", "| walk-turn-left"]
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["config"]["split"] == "test" and result["summary"]["Pure IK"]["sequences"] == 4
    walk = result["per_content"]["Pure IK"]["walk"]
    assert walk["sequences"] == 2 and walk["frames"] == 148
    assert set(walk) == set(result["summary"]["Pure IK"]) | {"frames"}
    assert result["table"] == printed

    assert main(["eval", *data, "--split", "test_seen", "--json", str(tmp_path / "seen.json")]) == 0
    seen = json.loads((tmp_path / "seen.json").read_text())
    assert list(seen["per_content"]["Pure IK"]) == ["wave-both-hands"] and seen["config"]["split"] == "test_seen"
    capsys.readouterr()
    assert main(["eval", *data, "--split", "val"]) == 2
    assert "without val.txt; its splits: test, test_seen, train" in capsys.readouterr().err


def test_cli_leave_one_data_set_out_table(tmp_path, capsys):
    """``--leave-one-out D=CKPT``: each checkpoint scored on its left-out data set's list only."""
    import torch

    from avatarposer.data.dataset import build_dataset
    from avatarposer.learn.networks import build_model
    from avatarposer.learn.checkpoint import save_weights
    from avatarposer.data.synthetic import synthetic_motion

    for folder, kind, seeds in (("walks", "walk", (0, 1)), ("reaches", "reach", (2, 3, 4))):
        (tmp_path / folder).mkdir()
        for k in seeds:
            synthetic_motion(kind, seconds=1.0, seed=k).save(tmp_path / folder / f"{kind}{k}.npz")
    build_dataset([tmp_path / "walks", tmp_path / "reaches"], tmp_path / "ds", workers=1, split="dataset",
                  held_out=["walks"])
    torch.manual_seed(0)
    ckpt = save_weights(build_model("default", embed_dim=16, num_layers=1, num_heads=2), tmp_path / "tiny.pt")
    assert main(["eval", "--data", str(tmp_path / "ds"), "--leave-one-out", f"walks={ckpt}", f"reaches={ckpt}",
                 "--json", str(tmp_path / "lodo.json")]) == 0
    text = capsys.readouterr().out
    assert "walks (left out, 2 clips)" in text and "reaches (left out, 3 clips)" in text
    result = json.loads((tmp_path / "lodo.json").read_text())["leave_one_out"]
    assert [len(result[d]["sequences"]) for d in ("walks", "reaches")] == [2, 3]
    assert main(["eval", "--data", str(tmp_path / "ds"), "--leave-one-out", "walks"]) == 2  # not D=CKPT
