import hashlib
import json
import os
import shutil
import tarfile
import time
import warnings

import numpy as np
import pytest

from avatarposer.data import dataset
from avatarposer.cli import main
from avatarposer.data.dataset import (DatasetError, build_dataset, load_motion_file, read_dataset_list, read_manifest,
                                      split_names)
from avatarposer.data.motion import Motion
from avatarposer.data.synthetic import synthetic_motion


def _clip(path, kind="walk", seed=0, fps=30.0, seconds=0.5):
    path.parent.mkdir(parents=True, exist_ok=True)
    return synthetic_motion(kind, seconds=seconds, fps=fps, seed=seed).save(path)


def _amass(path, frames=12):
    rng = np.random.default_rng(1)
    np.savez(path, poses=rng.normal(0, 0.2, (frames, 156)), trans=np.cumsum(rng.normal(0, 0.01, (frames, 3)), 0),
             betas=np.zeros(16), gender=np.array("male"), mocap_framerate=np.array(120.0))
    return path


@pytest.fixture
def folder(tmp_path):
    src = tmp_path / "src"
    for i in range(10):
        _clip(src / "sub" / f"clip{i:02d}.npz", seed=i)
    _amass(src / "amass_poses.npz")
    (src / "broken.npz").write_bytes(b"not a zip file")
    (src / "notes.json").write_text("{}")  # not a motion: ignored
    return src


def test_build_folder_writes_motions_split_and_manifest(folder, tmp_path):
    out = tmp_path / "data"
    m = build_dataset([folder], out, fps=60, test_fraction=0.1, seed=0, workers=1).manifest
    assert m["counts"] == {"clips": 11, "train": 10, "test": 1, "test_seen": 0, "skipped": 1}
    assert "broken" in m["skipped"] and "cannot read" in m["skipped"]["broken"]
    train, test = read_dataset_list(out, "train"), read_dataset_list(out, "test")
    names = sorted(p.stem for p in train + test)
    assert names == sorted([f"clip{i:02d}" for i in range(10)] + ["amass_poses"])
    assert ([p.stem for p in train], [p.stem for p in test]) == split_names(names, 0.1, 0)
    motion = Motion.load(out / "motions" / "clip03.npz")
    assert motion.fps == 60 and motion.num_frames == 29  # 15 frames at 30 fps -> 29 at 60 fps
    assert motion.source == str(folder / "sub" / "clip03.npz")
    assert Motion.load(out / "motions" / "amass_poses.npz").num_frames == 6  # 12 frames at 120 fps -> 6
    assert "neutral mean-shape skeleton" in m["clips"]["amass_poses"]["warnings"][0]  # warnings kept per clip
    assert m["total_frames"] == 10 * 29 + 6 and m["fps"] == 60.0
    assert m["duration_h"] == pytest.approx(m["duration_s"] / 3600, abs=1e-4)
    assert json.loads((out / "manifest.json").read_text()) == m
    assert m["clips"]["clip03"]["split"] in ("train", "test")
    assert m["clips"]["clip03"]["converter"] == m["converter_versions"]["npz"] != m["converter_versions"]["bvh"]


def test_rebuild_reuses_unchanged_clips_and_notices_changes(folder, tmp_path, monkeypatch):
    out = tmp_path / "data"
    build_dataset([folder], out, workers=1)
    again = build_dataset([folder], out, workers=1)
    assert (again.converted, again.cached) == (0, 12)
    _clip(folder / "sub" / "clip04.npz", seed=99, seconds=1.0)  # new content: size and mtime change
    os.utime(folder / "sub" / "clip04.npz", (1e9, 1e9))
    (folder / "sub" / "clip05.npz").unlink()
    changed = build_dataset([folder], out, workers=1)
    assert changed.converted == 1 and changed.manifest["counts"]["clips"] == 10
    assert Motion.load(out / "motions" / "clip04.npz").num_frames == 59
    assert not (out / "motions" / "clip05.npz").exists()  # output of a removed source is cleared
    assert "motions/clip05.npz" not in (out / "train.txt").read_text() + (out / "test.txt").read_text()
    monkeypatch.setattr(dataset, "converter_version", lambda suffix: f"{suffix}-v2")
    assert build_dataset([folder], out, workers=1).converted == 11  # new converter: everything again


def test_archive_members_are_streamed(tmp_path):
    clips = tmp_path / "clips"
    for i in range(3):
        _clip(clips / "data" / f"m{i}.npz", seed=i)
    (clips / "data" / "m0.json").write_text("{}")
    archive = tmp_path / "motions.tar.xz"
    with tarfile.open(archive, "w:xz") as tar:
        tar.add(clips, arcname="set")
    out = tmp_path / "data"
    report = build_dataset([archive], out, test_fraction=0.34, workers=1)
    assert report.manifest["counts"] == {"clips": 3, "train": 2, "test": 1, "test_seen": 0, "skipped": 0}
    assert report.manifest["clips"]["m1"]["source"] == "motions.tar.xz:set/data/m1.npz"
    assert Motion.load(out / "motions" / "m1.npz").source == "motions.tar.xz:set/data/m1.npz"
    src = report.manifest["sources"][0]
    assert src["kind"] == "archive" and src["size"] == archive.stat().st_size and len(src["sha256"]) == 64
    assert not list(tmp_path.glob("avatarposer-*"))  # no member left on disk
    assert build_dataset([archive], out, test_fraction=0.34, workers=1).cached == 3


def test_list_files_fixed_test_sources_and_name_collisions(tmp_path):
    a, b = _clip(tmp_path / "a" / "x.npz", seed=1), _clip(tmp_path / "b" / "x.npz", seed=2)
    held_out = _clip(tmp_path / "held" / "y.npz", seed=3)
    listing = tmp_path / "train_split.txt"
    listing.write_text(f"# train clips\n{a}\n\nb/x.npz\nmissing/z.npz\n")
    report = build_dataset([listing], tmp_path / "data", test_sources=[held_out.parent], workers=1)
    m = report.manifest
    assert m["split"]["method"] == "test sources"
    assert sorted(m["clips"]) == ["b__x", "x", "y", "z"]
    assert m["clips"]["x"]["source"] == str(a) and m["clips"]["b__x"]["source"] == str(b)
    assert "no such file" in m["skipped"]["z"]
    assert [p.stem for p in read_dataset_list(tmp_path / "data", "test")] == ["y"]
    assert sorted(p.stem for p in read_dataset_list(tmp_path / "data", "train")) == ["b__x", "x"]


def test_split_names_is_deterministic_per_seed():
    names = [f"c{i}" for i in range(50)]
    train, test = split_names(names[::-1], 0.1, 0)
    assert len(test) == 5 and sorted(train + test) == sorted(names)
    assert split_names(names, 0.1, 0) == (train, test)  # input order does not matter
    assert split_names(names, 0.1, 1)[1] != test


def test_bad_build_arguments(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such source"):
        build_dataset([tmp_path / "nowhere"], tmp_path / "out", workers=1)
    with pytest.raises(ValueError, match=r"test fraction must be in \[0, 1\)"):
        build_dataset([tmp_path], tmp_path / "out", test_fraction=1.0)
    (tmp_path / "x.csv").write_text("")
    with pytest.raises(ValueError, match="unsupported source"):
        build_dataset([tmp_path / "x.csv"], tmp_path / "out", workers=1)


@pytest.mark.slow  # starts two worker processes
def test_worker_pool_matches_in_process_build(tmp_path):
    for i in range(4):
        _clip(tmp_path / "src" / f"c{i}.npz", seed=i)
    one = build_dataset([tmp_path / "src"], tmp_path / "one", workers=1).manifest
    two = build_dataset([tmp_path / "src"], tmp_path / "two", workers=2).manifest
    assert one["counts"] == two["counts"] and one["total_frames"] == two["total_frames"]
    for name in one["clips"]:
        np.testing.assert_array_equal(Motion.load(tmp_path / "one" / "motions" / f"{name}.npz").poses,
                                      Motion.load(tmp_path / "two" / "motions" / f"{name}.npz").poses)


def test_cli_export_then_import_round_trips(tmp_path, capsys):
    motion = synthetic_motion("reach", seconds=0.5, seed=2)
    motion.save(tmp_path / "m.npz")
    assert main(["data", "export", str(tmp_path / "m.npz"), "--out", str(tmp_path / "m.bvh")]) == 0
    assert main(["data", "import", str(tmp_path / "m.bvh"), "--out", str(tmp_path / "back.npz"), "--fps", "60",
                 "--keep-height"]) == 0
    assert "wrote" in capsys.readouterr().out
    back = Motion.load(tmp_path / "back.npz")
    assert back.num_frames == motion.num_frames
    np.testing.assert_allclose(back.forward_kinematics()[0], motion.forward_kinematics()[0], atol=1e-3)
    assert load_motion_file(tmp_path / "back.npz", fps=30).num_frames == 15


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    assert main(["data", "import", str(tmp_path / "absent.bvh"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "absent.bvh: no such file" in capsys.readouterr().err
    (tmp_path / "m.txt").write_text("")
    assert main(["data", "import", str(tmp_path / "m.txt"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "unsupported motion file type '.txt'" in capsys.readouterr().err


@pytest.mark.shared
def test_build_real_bvh_clips(bandai_bvh_dir, tmp_path, capsys):
    clips = shutil.copytree(bandai_bvh_dir, tmp_path / "clips")
    (clips / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")  # a malformed clip is skipped
    assert main(["data", "build", str(clips), "--out", str(tmp_path / "bn"), "--workers", "1",
                 "--test-fraction", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "5 clips (4 train, 1 test)" in out and "1 skipped" in out and "skipped broken: BvhError" in out
    manifest = json.loads((tmp_path / "bn" / "manifest.json").read_text())
    walk = manifest["clips"]["dataset-2_walk_normal_001"]
    assert walk["status"] == "ok" and walk["frames"] == 545  # 273 frames at 30 fps
    pos, _ = Motion.load(tmp_path / "bn" / walk["file"]).forward_kinematics()
    assert 1.3 < np.median(pos[:, 15, 2]) < 1.9  # head height of a standing adult [m]


# ------------------------------------------------------------------ splits ---

# Bandai-like clip names: the five default held-out contents and three others, 3 takes each.
_CONTENTS = dataset.BANDAI_HELD_OUT_CONTENTS + ("walk", "run", "wave-both-hands")
_STYLES = ("normal", "active", "elderly")


@pytest.fixture
def bandai_names(tmp_path):
    src = tmp_path / "bandai"
    for i, content in enumerate(_CONTENTS):
        for j, style in enumerate(_STYLES):
            _clip(src / f"dataset-2_{content}_{style}_{j + 1:03d}.npz", seed=3 * i + j, seconds=0.3)
    return src


def _listed(out, split):
    return {p.stem for p in read_dataset_list(out, split)} if (out / f"{split}.txt").is_file() else set()


def test_clip_content_and_performer():
    assert dataset.clip_content("dataset-2_walk-turn-left_feminine_001") == "walk-turn-left"
    assert dataset.clip_content("motions/dataset-2_run_active_012") == "run"
    assert dataset.clip_content("B3_-_walk1_poses") == "B3_-_walk1"
    assert dataset.clip_performer("CMU/01/01_01_poses") == "CMU/01" and dataset.clip_performer("x") == ""


def test_content_split_holds_out_whole_contents(bandai_names, tmp_path, capsys):
    out = tmp_path / "data"
    assert main(["data", "build", str(bandai_names), "--out", str(out), "--split", "content", "--workers", "1",
                 "--test-fraction", "0.34"]) == 0
    assert "holding out raise-up-both-hands" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["split"]["method"] == "content"
    assert manifest["split"]["held_out"] == sorted(dataset.BANDAI_HELD_OUT_CONTENTS)  # Bandai's default
    train, test, seen = _listed(out, "train"), _listed(out, "test"), _listed(out, "test_seen")
    assert {dataset.clip_content(n) for n in test} == set(dataset.BANDAI_HELD_OUT_CONTENTS) and len(test) == 15
    assert {dataset.clip_content(n) for n in train} == {"walk", "run", "wave-both-hands"}
    assert len(seen) == 3 and not seen & train and not test & (train | seen)  # 34 % of the 9 seen-content clips
    assert {dataset.clip_content(n) for n in seen} <= {"walk", "run", "wave-both-hands"}
    assert len(train | test | seen) == 24
    assert manifest["counts"] == {"clips": 24, "train": 6, "test": 15, "test_seen": 3, "skipped": 0}
    assert {manifest["clips"][n]["split"] for n in seen} == {"test_seen"}

    chosen = build_dataset([bandai_names], tmp_path / "walk", split="content", held_out=["walk", "run"],
                           test_fraction=0.2, workers=1).manifest
    assert chosen["split"]["held_out"] == ["run", "walk"] and chosen["counts"]["test"] == 6
    assert {dataset.clip_content(n) for n in _listed(tmp_path / "walk", "test")} == {"walk", "run"}
    random = build_dataset([bandai_names], out, workers=1).manifest  # back to a random split: no test_seen left
    assert "held_out" not in random["split"] and not (out / "test_seen.txt").exists()


def test_unknown_held_out_content_is_a_clear_error(bandai_names, tmp_path, capsys):
    assert main(["data", "build", str(bandai_names), "--out", str(tmp_path / "d"), "--split", "content",
                 "--held-out", "walk", "jump", "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "held-out group(s) ['jump'] have no clip" in err and "walk-turn-left" in err  # names the contents there
    with pytest.raises(ValueError, match="nothing would be left to train on"):
        build_dataset([bandai_names], tmp_path / "e", split="content", held_out=list(_CONTENTS), workers=1)
    with pytest.raises(ValueError, match=f"split must be one of {', '.join(dataset.SPLITS)}, got 'style'"):
        build_dataset([bandai_names], tmp_path / "f", split="style", workers=1)


def test_content_split_of_other_names_draws_contents_at_random(tmp_path):
    for i, content in enumerate(("jog", "kick", "sit", "jump", "bow")):
        for take in range(2):
            _clip(tmp_path / "src" / f"{content}_{take + 1:02d}_poses.npz", seed=2 * i + take, seconds=0.3)
    m = build_dataset([tmp_path / "src"], tmp_path / "d", split="content", test_fraction=0.2, seed=3,
                      workers=1).manifest
    (held,) = m["split"]["held_out"]  # round(0.2 * 5 contents) = 1, drawn with the seed
    assert {dataset.clip_content(n) for n in _listed(tmp_path / "d", "test")} == {held}
    assert m["counts"]["test"] == 2 and held not in {dataset.clip_content(n) for n in _listed(tmp_path / "d", "train")}


def test_performer_split_holds_out_subjects_of_an_amass_layout(tmp_path):
    src = tmp_path / "amass"
    for s, subject in enumerate(("01", "02", "03", "04")):
        for take in range(3):
            _clip(src / "CMU" / subject / f"{subject}_{take + 1:02d}_poses.npz", seed=3 * s + take, seconds=0.3)
    m = build_dataset([src], tmp_path / "d", split="performer", held_out=["CMU/02"], test_fraction=0.34,
                      workers=1).manifest
    assert m["split"] == {"method": "performer", "test_fraction": 0.34, "seed": 0, "held_out": ["CMU/02"]}
    assert _listed(tmp_path / "d", "test") == {"02_01_poses", "02_02_poses", "02_03_poses"}
    train, seen = _listed(tmp_path / "d", "train"), _listed(tmp_path / "d", "test_seen")
    assert len(seen) == 3 and not seen & train and len(train) == 6 and not any(n.startswith("02_") for n in train)


# ------------------------------------------------ nothing outside --out ---

def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _edit_manifest(out, change):
    manifest = json.loads((out / "manifest.json").read_text())
    change(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))


def test_rebuild_removes_only_its_own_unchanged_outputs(tmp_path):
    src, out, outside = tmp_path / "src", tmp_path / "data", tmp_path / "outside"
    for i in range(3):
        _clip(src / f"c{i}.npz", seed=i, seconds=0.3)
    build_dataset([src], out, workers=1)
    outside.mkdir()
    canaries = {name: outside / f"{name}.txt" for name in ("absolute", "dotdot", "linked")}
    for name, path in canaries.items():
        path.write_text(f"precious {name}")
    (out / "motions" / "link.npz").symlink_to(canaries["linked"])
    (out / "motions" / "edited.npz").write_bytes(b"a user's own file")
    long_name = "n" * 300
    record = {"status": "ok", "frames": 1, "duration_s": 0.1}
    stale = {  # each with the sha256 of what it names: the path checks alone must refuse them
        "absolute": {**record, "file": str(canaries["absolute"]), "sha256": _sha(canaries["absolute"])},
        "dotdot": {**record, "file": "../outside/dotdot.txt", "sha256": _sha(canaries["dotdot"])},
        "link": {**record, "file": "motions/link.npz", "sha256": _sha(canaries["linked"])},
        "edited": {**record, "file": "motions/edited.npz", "sha256": "0" * 64},
        "c1_copy": {**record, "file": "motions/c1.npz"},  # a current clip's output
        long_name: {**record, "file": f"motions/{long_name}.npz", "sha256": "0" * 64},
    }
    _edit_manifest(out, lambda m: m["clips"].update(stale))
    (src / "c2.npz").unlink()  # its output is the build's own, unchanged: removed
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = build_dataset([src], out, workers=1)
    assert report.manifest["counts"]["clips"] == 2 and not (out / "motions" / "c2.npz").exists()
    for name, path in canaries.items():
        assert path.read_text() == f"precious {name}"
    assert (out / "motions" / "link.npz").is_symlink() and (out / "motions" / "edited.npz").is_file()
    assert (out / "motions" / "c1.npz").is_file()
    messages = [str(w.message) for w in caught if "left alone" in str(w.message)]
    assert len(messages) == 6 and all(len(m) < 400 for m in messages)
    for named in (str(canaries["absolute"]), "data/../outside/dotdot.txt", "motions/link.npz", "motions/edited.npz",
                  "motions/c1.npz", "nnnnnnnn"):
        assert any(named in m for m in messages), named
    assert any("sha256 differs" in m for m in messages) and any("symbolic link" in m for m in messages)


def test_cli_rebuild_with_a_hostile_manifest_exits_cleanly(tmp_path, capsys):
    src, out = tmp_path / "src", tmp_path / "data"
    _clip(src / "a.npz", seed=1, seconds=0.3)
    _clip(src / "b.npz", seed=2, seconds=0.3)
    assert main(["data", "build", str(src), "--out", str(out), "--workers", "1"]) == 0
    canary = tmp_path / "canary.txt"
    canary.write_text("keep me")
    _edit_manifest(out, lambda m: m["clips"].update(
        gone={"status": "ok", "file": str(canary), "sha256": _sha(canary), "frames": 1, "duration_s": 0.1}))
    with pytest.warns(UserWarning, match="canary.txt: left alone"):
        assert main(["data", "build", str(src), "--out", str(out), "--workers", "1"]) == 0
    assert canary.read_text() == "keep me"


@pytest.mark.parametrize("content", [b"\xff\xfe{\"manifest_version\": 1}", b"[" * 100_000 + b"]" * 100_000,
                                     b'{"manifest_version": 1, "clips": []}',
                                     b'{"manifest_version": 1, "clips": {"a": {"status": "ok", "file": 5}}}',
                                     b'{"manifest_version": 1, "clips": {"a": {"status": "ok", "file": "x", '
                                     b'"frames": true, "duration_s": 1}}}',
                                     b'{"manifest_version": 1, "lists": {"test_seen.txt": 7}}'],
                         ids=["not-utf8", "deep", "clips-list", "file-int", "frames-bool", "lists-int"])
def test_an_unreadable_manifest_is_ignored_with_a_warning(tmp_path, content):
    src, out = tmp_path / "src", tmp_path / "data"
    _clip(src / "a.npz", seed=1, seconds=0.3)
    build_dataset([src], out, workers=1)
    (out / "manifest.json").write_bytes(content)
    with pytest.warns(UserWarning, match=r"manifest\.json: .*the old manifest is ignored"):
        report = build_dataset([src], out, workers=1)
    assert (report.converted, report.cached) == (1, 0) and (out / "motions" / "a.npz").is_file()


def test_read_manifest_and_split_lists_raise_typed_errors(tmp_path):
    src, out = tmp_path / "src", tmp_path / "data"
    _clip(src / "a.npz", seed=1, seconds=0.3)
    build_dataset([src], out, workers=1)
    good = (out / "manifest.json").read_bytes()
    assert read_manifest(out)["clips"]["a"]["sha256"] == _sha(out / "motions" / "a.npz")
    manifest = json.loads(good)
    cases = {
        b"\xff\xfe": "not UTF-8 text", b"[" * 100_000: "JSON nested too deep", b"{": "not JSON",
        b"[1]": "a manifest is a JSON object, got list",
        json.dumps({**manifest, "clips": {"a": {**manifest["clips"]["a"], "size": "big"}}}).encode():
            "clip 'a': size 'big' must be of type int",
        json.dumps({**manifest, "clips": {"a": {**manifest["clips"]["a"], "file": "../ds"}}}).encode():
            r"clip 'a': file '\.\./ds': leads out of the data set folder",
        json.dumps({**manifest, "clips": {"a": {**manifest["clips"]["a"], "file": "/etc/passwd"}}}).encode():
            "clip 'a': file '/etc/passwd': an absolute path",
        b'{"manifest_version": 1, "size": ' + b"9" * 5000 + b"}": "cannot read as JSON",
    }
    for content, message in cases.items():
        (out / "manifest.json").write_bytes(content)
        with pytest.raises(DatasetError, match=r"manifest\.json: " + message) as info:
            read_manifest(out)
        assert len(str(info.value)) < 400
    lists = {b"motions/a.npz\n\xff\n": "not UTF-8 text", b"../ds\n": "line 1: '../ds': leads out",
             b"\n/etc/passwd\n": "line 2: '/etc/passwd': an absolute path",
             ("x" * 300).encode() + b"\n": "a file or folder name longer than 255 bytes",
             b"motions/a\x00.npz\n": "control characters"}
    for content, message in lists.items():
        (out / "train.txt").write_bytes(content)
        with pytest.raises(DatasetError, match=r"train\.txt: .*" + message):
            read_dataset_list(out, "train")
    with pytest.raises(DatasetError, match="is not a split name"):
        read_dataset_list(out, "../train")


def test_outputs_that_are_links_are_refused_before_any_work(tmp_path):
    src, outside = tmp_path / "src", tmp_path / "outside"
    _clip(src / "a.npz", seed=1, seconds=0.3)
    outside.mkdir()
    out = tmp_path / "d1"
    out.mkdir()
    (out / "motions").symlink_to(outside)
    with pytest.raises(DatasetError, match=r"d1/motions: a link or a file, not a folder"):
        build_dataset([src], out, workers=1)
    out = tmp_path / "d2"
    out.mkdir()
    (out / "train.txt").symlink_to(outside / "train.txt")
    with pytest.raises(DatasetError, match=r"d2/train\.txt: a link or a folder"):
        build_dataset([src], out, workers=1)
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="not a folder"):
        build_dataset([src], tmp_path / "file", workers=1)
    assert list(outside.iterdir()) == []


def test_a_300_character_member_name_is_cut_to_a_file_name(tmp_path):
    _clip(tmp_path / "c.npz", seed=1, seconds=0.3)
    with tarfile.open(tmp_path / "long.tar", "w") as tar:
        tar.add(tmp_path / "c.npz", arcname="set/" + "L" * 300 + ".npz")
    m = build_dataset([tmp_path / "long.tar"], tmp_path / "d", workers=1).manifest
    (name,) = m["clips"]
    assert m["counts"]["clips"] == 1 and name == "L" * dataset.MAX_NAME_CHARS
    assert read_dataset_list(tmp_path / "d", "train") + read_dataset_list(tmp_path / "d", "test") == [
        tmp_path / "d" / "motions" / f"{name}.npz"]


@pytest.mark.filterwarnings("ignore:.*neutral mean-shape skeleton")
def test_a_1_hz_amass_file_is_refused_before_resampling(tmp_path):
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "slow_poses.npz", poses=rng.normal(0, 0.1, (2000, 156)), trans=np.zeros((2000, 3)),
             mocap_framerate=np.array(1.0))
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"slow_poses\.npz: resampling 2000 frames at 1 fps to 60 fps .* at most 16x"):
        load_motion_file(tmp_path / "slow_poses.npz", fps=60, keep_height=True)
    assert time.perf_counter() - start < 5


def test_split_by_dataset_writes_leave_one_out_lists(tmp_path):
    """Two sources, two data sets: each clip is labelled with its source; every data set gets test_D.txt
    and train_without_D.txt, and --held-out names the one in test.txt."""
    from avatarposer.data.dataset import build_dataset, dataset_name, read_dataset_list
    from avatarposer.data.synthetic import synthetic_motion

    for folder, seeds in (("walks", (0, 1, 2)), ("reaches", (3, 4))):
        (tmp_path / folder).mkdir()
        for k in seeds:
            synthetic_motion("walk" if folder == "walks" else "reach", seconds=0.5, seed=k).save(
                tmp_path / folder / f"clip{k}.npz")
    assert dataset_name(tmp_path / "walks") == "walks" and dataset_name("x/cmu-acrnn-bvh.tar.xz") == "cmu-acrnn-bvh"
    out = tmp_path / "ds"
    report = build_dataset([tmp_path / "walks", tmp_path / "reaches"], out, workers=1, split="dataset",
                           held_out=["reaches"])
    clips = report.manifest["clips"]
    assert {c["dataset"] for c in clips.values()} == {"walks", "reaches"}
    assert len(read_dataset_list(out, "test")) == 2 and len(read_dataset_list(out, "test_reaches")) == 2
    assert len(read_dataset_list(out, "train_without_reaches")) == 3
    assert len(read_dataset_list(out, "test_walks")) == 3 and len(read_dataset_list(out, "train_without_walks")) == 2
    assert report.manifest["split"]["leave_one_out"] == ["reaches", "walks"]


def test_fps_overrides_read_matching_clips_at_their_true_rate(tmp_path, capsys):
    """``data build --fps-in salsa/=60``: clips under any ``salsa/`` folder are read at 60 Hz, not their header's 120."""
    assert dataset.parse_fps_overrides(["salsa/=60", "*.bvh=30", "24"]) == (("salsa/", 60.0), ("*.bvh", 30.0),
                                                                            ("*", 24.0))
    for bad in ("salsa/=", "salsa/=fast", "=60", "salsa/=0", "salsa/=nan", "x=1e9"):
        with pytest.raises(ValueError, match="PATTERN=FPS"):
            dataset.parse_fps_overrides([bad])
    rules = dataset.parse_fps_overrides(["salsa/=60", "*/martial/0?.bvh=100"])
    assert dataset.fps_override("cmu-acrnn-bvh/salsa/01.bvh", rules) == 60.0
    assert dataset.fps_override("salsa/01.bvh", rules) == 60.0
    assert dataset.fps_override("cmu-acrnn-bvh/martial/03.bvh", rules) == 100.0
    assert dataset.fps_override("cmu-acrnn-bvh/notsalsa/01.bvh", rules) is None
    assert dataset.fps_override("indian/04.bvh", rules) is None
    from avatarposer.data.retarget import export_bvh

    clips = tmp_path / "set"
    motion = synthetic_motion("walk", seconds=1.0, fps=120.0, seed=0)
    for folder in ("salsa", "indian"):
        (clips / folder).mkdir(parents=True)
        export_bvh(motion, clips / folder / f"{folder}01.bvh")  # header: 120 fps
    archive = tmp_path / "acrnn-like.tar.xz"
    with tarfile.open(archive, "w:xz") as tar:
        tar.add(clips, arcname="acrnn-like")
    out = tmp_path / "data"
    assert main(["data", "build", str(archive), "--fps-in", "salsa/=60", "--out", str(out), "--workers", "1",
                 "--test-fraction", "0"]) == 0
    m = read_manifest(out)
    salsa, indian = m["clips"]["salsa01"], m["clips"]["indian01"]
    assert salsa["fps_in"] == 60.0 and "fps_in" not in indian
    assert salsa["duration_s"] == pytest.approx(2 * indian["duration_s"], abs=0.02)  # half speed, twice as long
    assert indian["duration_s"] == pytest.approx(motion.duration, abs=0.02)
    assert m["settings"]["fps_in"] == [["salsa/", 60.0]]
    single = tmp_path / "one.npz"
    assert main(["data", "import", str(clips / "salsa" / "salsa01.bvh"), "--fps-in", "60", "--out", str(single)]) == 0
    assert Motion.load(single).duration == pytest.approx(salsa["duration_s"], abs=0.02)
