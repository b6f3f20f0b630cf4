"""Shared fixtures and process settings.

* ``MUJOCO_GL`` is ``osmesa`` (software GL, headless) unless set, from before any test module
  is imported (``pytest_configure``), so no test depends on which module imports MuJoCo first.
* Every test starts with one torch thread (tiny tensors: one thread is much faster on a shared
  CPU), reset before each test so a test that changes it (``train(threads=...)``) leaks nothing.
* ``shared_dir``: the read-only ../shared folder with the Bandai Namco mocap. Under CI (CI=true)
  a missing ../shared is a failure; elsewhere the tests that need it skip.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATASET_ARCHIVE = SHARED / "data" / "bandai-namco-research-motiondataset-2.tar.xz"


def pytest_configure(config):
    os.environ.setdefault("MUJOCO_GL", "osmesa")


@pytest.fixture(autouse=True)
def one_torch_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not DATASET_ARCHIVE.is_file():
        msg = f"{DATASET_ARCHIVE} is missing: tests that use real mocap need ../shared beside the checkout"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return SHARED


# Real BVH clips the tests extract from the archive, one temporary folder per set (never into the project).
BVH_SETS: dict[str, tuple[str, ...]] = {
    "mixed": ("walk_normal_001", "run_active_001", "wave-both-hands_normal_001", "walk-turn-left_feminine_001",
              "raise-up-right-hand_exhausted_001"),
    "walk_pair": ("walk_normal_004", "walk_normal_005"),
}


@pytest.fixture(scope="session")
def bandai_clip_sets(shared_dir, tmp_path_factory) -> dict[str, Path]:
    """The ``BVH_SETS`` clips, extracted in one pass over the archive: set name -> folder."""
    import tarfile

    folders = {name: tmp_path_factory.mktemp(f"bandai_{name}") for name in BVH_SETS}
    wanted = {clip: name for name, clips in BVH_SETS.items() for clip in clips}
    found = set()
    with tarfile.open(DATASET_ARCHIVE, "r:xz") as tar:
        for member in tar:
            hit = next((w for w in wanted if member.name.endswith(f"_{w}.bvh")), None)
            if hit:
                member.name = Path(member.name).name
                tar.extract(member, folders[wanted[hit]], filter="data")
                found.add(hit)
                if len(found) == len(wanted):
                    break
    return folders


@pytest.fixture(scope="session")
def bandai_bvh_dir(bandai_clip_sets) -> Path:
    """A folder of five real BVH clips of different contents (``BVH_SETS["mixed"]``)."""
    return bandai_clip_sets["mixed"]


@pytest.fixture(scope="session")
def bandai_walk_pair_dir(bandai_clip_sets) -> Path:
    """A folder of two real walks of one style (``BVH_SETS["walk_pair"]``), e.g. to stitch."""
    return bandai_clip_sets["walk_pair"]


ACRNN_ARCHIVE = SHARED / "data" / "cmu-acrnn-bvh.tar.xz"
# acRNN CMU clips (Daz rig) the tests extract: a martial-arts clip (header right, 120 fps) and a salsa one (the
# header says 120, the capture is 60).
ACRNN_CLIPS = ("martial/05.bvh", "salsa/03.bvh")


@pytest.fixture(scope="session")
def acrnn_bvh_dir(shared_dir, tmp_path_factory) -> Path:
    """A folder with the ``ACRNN_CLIPS`` (``martial/05.bvh``, ``salsa/03.bvh``) from ../shared's acRNN archive."""
    import tarfile

    if not ACRNN_ARCHIVE.is_file():
        pytest.skip(f"{ACRNN_ARCHIVE} is missing")
    folder = tmp_path_factory.mktemp("acrnn")
    with tarfile.open(ACRNN_ARCHIVE, "r:xz") as tar:
        for member in tar:
            clip = next((c for c in ACRNN_CLIPS if member.name.endswith("/" + c)), None)
            if clip:
                member.name = clip
                tar.extract(member, folder, filter="data")
    return folder


def write_motion_dataset(root: Path, frames=(60, 50, 20), test_frames=45, folder: str = "motions") -> Path:
    """A training data set under ``root``: smooth random 60 fps motions of ``frames`` frames in
    ``root/folder``, listed in ``train.txt``, and one of ``test_frames`` frames in ``test.txt``."""
    import math

    import numpy as np

    from avatarposer.data.motion import Motion
    from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS

    (root / folder).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    names = []
    for i, n in enumerate((*frames, test_frames)):
        t = np.arange(n)[:, None, None] / 60
        poses = 0.3 * np.sin(2 * np.pi * (0.5 + rng.random((1, 22, 3))) * t + 6 * rng.random((1, 22, 3)))
        poses[:, 0] = (math.pi / 2, 0, 0)
        trans = np.concatenate([0.5 * t[:, 0], 0 * t[:, 0], 0.9 + 0 * t[:, 0]], -1)
        name = f"{folder}/c{i}.npz" if folder else f"c{i}.npz"
        Motion(poses, trans, NEUTRAL_REST_JOINTS, 60, f"clip {i}").save(root / name)
        names.append(name)
    (root / "train.txt").write_text("\n".join(names[:-1]) + "\n")
    (root / "test.txt").write_text(names[-1] + "\n")
    return root
