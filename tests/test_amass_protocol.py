"""avatarposer.evaluate.protocols and scripts/amass_protocol.sh on a tiny AMASS tree written here."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from avatarposer.evaluate.protocols import (PROTOCOL_2_TEST, PROTOCOL_2_TRAIN, AmassProtocolError, localize_split_list,
                                            official_name, subset_folder, table_1, write_protocol_lists)
from avatarposer.errors import AvatarPoserError
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS, PARENTS

REPO = Path(__file__).resolve().parents[1]
AUTHORS_ROOT = "/local/home/jiaxjiang/Projects/Datasets/amass"  # the prefix of the official lists' lines
# Local folder -> subject -> takes. BMLrub and HDM05 use the current AMASS names, the lists the 2019 ones.
TREE = {
    "CMU": {"01": ["01_01", "01_02", "01_03"], "02": ["02_01"]},
    "BMLrub": {"rub001": ["0000_treadmill_norm", "0001_walk"]},
    "HDM05": {"dg": ["HDM_dg_01-01_01_120", "HDM_dg_01-02_01_120"]},
    "HumanEva": {"S1": ["Walking_1", "Jog_1"]},
    "Transitions_mocap": {"mazen_c3d": ["walk_jump", "jump_walk"]},
}
OFFICIAL_LISTS = {  # official folder -> (train takes, test takes) as <local subset>/<subject>/<take>
    "CMU": (["CMU/01/01_01", "CMU/01/01_03", "CMU/02/02_01"], ["CMU/01/01_02"]),
    "BioMotionLab_NTroje": (["BMLrub/rub001/0000_treadmill_norm"], ["BMLrub/rub001/0001_walk"]),
    "MPI_HDM05": (["HDM05/dg/HDM_dg_01-01_01_120"], ["HDM05/dg/HDM_dg_01-02_01_120"]),
}


def write_take(path, frames=240, fps=120.0, seed=0):
    """A smooth AMASS take: upright (root +90 deg about x, z-up), small sinusoidal joint angles, a slow walk."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None] / fps
    poses = 0.1 * np.sin(2 * np.pi * 0.8 * t + rng.uniform(0, 6, 156)) * rng.uniform(0.2, 1, 156)
    poses[:, :3] = [np.pi / 2, 0.0, 0.0]
    trans = np.c_[0.5 * t, np.zeros_like(t), np.full_like(t, 0.9)]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, poses=poses, trans=trans, betas=np.zeros(16), gender=np.array("female"),
             mocap_framerate=np.array(fps))


def write_body_models(folder):
    """SMPL-H-layout models: vertex j is joint j (identity regressor), one shape direction."""
    v = np.concatenate([NEUTRAL_REST_JOINTS, np.zeros((30, 3))])
    kin = np.array([[4294967295, *PARENTS[1:], *([20] * 15), *([21] * 15)], range(52)], dtype=np.uint32)
    for gender in ("female", "male", "neutral"):
        (folder / gender).mkdir(parents=True)
        np.savez(folder / gender / "model.npz", v_template=v, shapedirs=0.1 * v[:, :, None], J_regressor=np.eye(52),
                 kintree_table=kin)


def official_line(take: str, official: str) -> str:
    return f"{AUTHORS_ROOT}/{official}/{take.split('/', 1)[1]}_poses.npz"


@pytest.fixture
def amass_tree(tmp_path):
    root, splits = tmp_path / "amass", tmp_path / "data_split"
    seed = 0
    for subset, subjects in TREE.items():
        for subject, takes in subjects.items():
            for take in takes:
                write_take(root / subset / subject / f"{take}_poses.npz", seed=seed)
                seed += 1
    np.savez(root / "CMU" / "01" / "shape.npz", betas=np.zeros(16), gender=np.array("female"))
    for official, (train, test) in OFFICIAL_LISTS.items():
        (splits / official).mkdir(parents=True)
        extra = [f"{AUTHORS_ROOT}/CMU/01/shape.npz"] if official == "CMU" else []  # as in the official CMU list
        for phase, takes in (("train", train), ("test", test)):
            lines = [official_line(t, official) for t in takes] + (extra if phase == "test" else [])
            (splits / official / f"{phase}_split.txt").write_text("\n".join(lines) + "\n")
    write_body_models(tmp_path / "smplh")
    return root, splits, tmp_path / "smplh"


def test_subset_names_and_folders(amass_tree):
    root, _, _ = amass_tree
    assert official_name("BMLrub") == "BioMotionLab_NTroje" and official_name("CMU") == "CMU"
    assert subset_folder(root, "BioMotionLab_NTroje") == root / "BMLrub"
    with pytest.raises(FileNotFoundError, match=r"no AMASS subset folder MPI_Limits or PosePrior; folders there: "
                                                r"BMLrub, CMU, HDM05"):
        subset_folder(root, "MPI_Limits")


def test_official_lists_are_rerooted_and_renamed(amass_tree, tmp_path):
    root, splits, _ = amass_tree
    assert localize_split_list(splits / "MPI_HDM05" / "train_split.txt", root, "MPI_HDM05") == [
        "HDM05/dg/HDM_dg_01-01_01_120_poses.npz"]
    assert localize_split_list(splits / "CMU" / "test_split.txt", root, "CMU") == ["CMU/01/01_02_poses.npz"]  # no shape.npz
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{AUTHORS_ROOT}/CMU/01/01_01_poses.npz\n{AUTHORS_ROOT}/CMU/99/99_01_poses.npz\n")
    with pytest.raises(AmassProtocolError, match=r"bad\.txt: 1 of 2 listed files are not under .*amass/CMU, e\.g\. "
                                            r"\['/local/home/.*/CMU/99/99_01_poses\.npz'\]"):
        localize_split_list(bad, root, "CMU")
    bad.write_text("/somewhere/else/01_01_poses.npz\n")
    with pytest.raises(AmassProtocolError, match=r"is not under a CMU folder"):
        localize_split_list(bad, root, "CMU")
    with pytest.raises(AmassProtocolError, match="protocol 1 needs the official split lists"):
        write_protocol_lists(root, tmp_path / "lists")


def test_protocol_lists(amass_tree, tmp_path):
    root, splits, _ = amass_tree
    summary = write_protocol_lists(root, tmp_path / "lists", splits)
    assert summary["protocol1"] == {"train": 5, "test": 3}
    assert summary["protocol2"]["train"] == 8 and summary["protocol2"]["test"] == {"Transitions_mocap": 2, "HumanEva": 2}
    assert summary["protocol2"]["missing_train_subsets"] == [s for s in PROTOCOL_2_TRAIN
                                                             if s not in ("CMU", "BioMotionLab_NTroje", "MPI_HDM05")]
    lines = (tmp_path / "lists" / "protocol2_test_HumanEva.txt").read_text().split()
    assert lines == ["HumanEva/S1/Jog_1_poses.npz", "HumanEva/S1/Walking_1_poses.npz"]


def test_table_1_rows_and_all_row(tmp_path):
    def result(name, mpjpe, n):
        path = tmp_path / f"{name}.json"
        row = {"mpjre": 3.0, "mpjpe": mpjpe, "mpjve": 20.0, "jitter": 10.0, "sequences": n}
        path.write_text(json.dumps({"summary": {"run": row, "Ground truth": {"jitter": 5.0}}}))
        return path

    text = table_1([("Protocol 1", "CMU+BMLrub+HDM05", result("p1", 4.0, 3)),
                    ("Protocol 2", "Transitions_mocap", result("t", 6.0, 1)),
                    ("Protocol 2", "HumanEva", result("h", 10.0, 3))])
    lines = text.splitlines()
    assert lines[0] == ("| Protocol | Test set | MPJRE [deg] | MPJPE [cm] | MPJVE [cm/s] | Jitter [10^2 m/s^3] "
                        "| Sequences |")
    assert lines[2] == "| Protocol 1 | CMU+BMLrub+HDM05 | 3.00 | 4.00 | 20.00 | 10.00 | 3 |"
    assert lines[-1] == "| Protocol 2 | all | 3.00 | 9.00 | 20.00 | 10.00 | 4 |"  # (6 + 3 * 10) / 4
    two = tmp_path / "two.json"
    two.write_text(json.dumps({"summary": {"a": {}, "b": {}}}))
    with pytest.raises(AmassProtocolError, match=r"two\.json: expected the results of one checkpoint, got rows \['a', 'b'\]"):
        table_1([("P", "x", two)])


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["1", "2"])
def test_script_end_to_end(amass_tree, tmp_path, protocol):
    """``scripts/amass_protocol.sh`` for one protocol (``PROTOCOLS``; one each, so each run stays under 30 s):
    the file lists, the data sets' splits, 2 training steps, the evaluations and Table 1."""
    root, splits, body = amass_tree
    work = tmp_path / "work"
    env = dict(os.environ, PYTHON=sys.executable, ITERS="2", BATCH_SIZE="8", WORKERS="1", IK="none", PROTOCOLS=protocol)
    done = subprocess.run(["bash", str(REPO / "scripts" / "amass_protocol.sh"), str(root), str(body), str(splits),
                           str(work)], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    manifest = json.loads((work / f"protocol{protocol}" / "data" / "manifest.json").read_text())
    clips = [c for c in manifest["clips"].values() if c["status"] == "ok"]
    train = {c["relative"] for c in clips if c["split"] == "train"}
    test = {c["relative"] for c in clips if c["split"] == "test"}
    table = done.stdout[done.stdout.index("| Protocol |"):].splitlines()
    assert table[0].startswith("| Protocol | Test set | MPJRE [deg] | MPJPE [cm] | MPJVE [cm/s] | Jitter [10^2 m/s^3]")
    rows = [row.split(" | ")[:2] for row in table[2:]], [row.split(" | ")[-1] for row in table[2:]]
    if protocol == "1":
        assert train == {f"{t}_poses.npz" for tr, _ in OFFICIAL_LISTS.values() for t in tr}
        assert test == {f"{t}_poses.npz" for _, te in OFFICIAL_LISTS.values() for t in te}
        assert rows == ([["| Protocol 1", "CMU+BMLrub+HDM05"]], ["3 |"])
    else:
        assert {Path(r).parts[0] for r in train} == {"CMU", "BMLrub", "HDM05"} and len(train) == 8
        assert {Path(r).parts[0] for r in test} == set(PROTOCOL_2_TEST) and len(test) == 4
        assert "training without the subsets absent" in done.stderr
        assert rows == ([["| Protocol 2", "Transitions_mocap"], ["| Protocol 2", "HumanEva"], ["| Protocol 2", "all"]],
                        ["2 |", "2 |", "4 |"])
    assert (work / "table1.md").read_text().splitlines() == table


def test_the_old_error_name_warns_and_is_the_new_class():
    import avatarposer.evaluate.protocols as protocols

    with pytest.warns(DeprecationWarning, match="AmassProtocolError"):
        assert protocols.ProtocolError is AmassProtocolError
    assert issubclass(AmassProtocolError, AvatarPoserError)
