"""The one settings checker: unknown keys and bad numbers get the same messages in every config."""
from __future__ import annotations

import math

import pytest

from avatarposer.config import check_numbers, config_from_dict
from avatarposer.data.contact import ContactRule
from avatarposer.errors import AvatarPoserError
from avatarposer.learn.train import TrainConfig
from sim_eval.mpc import MPPIConfig
from sim_eval.thresholds import Thresholds


@pytest.mark.parametrize("cls", [ContactRule, Thresholds, MPPIConfig])
def test_unknown_keys_are_refused_by_name(cls):
    with pytest.raises(AvatarPoserError, match=rf"ME\.json: unknown {cls.__name__} keys \['bogus'\]; valid keys: "):
        config_from_dict(cls, {"bogus": 1}, "ME.json")
    with pytest.raises(AvatarPoserError, match="expected a mapping"):
        config_from_dict(cls, [1, 2], "ME.json")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0, True, "3"])
def test_bad_numbers_are_refused_with_one_message(bad):
    for cls, field in ((ContactRule, "plant_speed"), (Thresholds, "skate_speed")):
        with pytest.raises(AvatarPoserError, match=rf"{cls.__name__}\.{field} must be a finite number >= 0, got"):
            cls(**{field: bad})
    with pytest.raises(AvatarPoserError, match=r"MPPIConfig\.noise must be a finite number > 0"):
        MPPIConfig(noise=bad if bad is not True else 0.0)


def test_a_train_config_is_built_from_a_dict_and_checked():
    assert config_from_dict(TrainConfig, {"iters": 3}).iters == 3
    with pytest.raises(AvatarPoserError, match=r"unknown TrainConfig keys \['lr_rate'\]"):
        TrainConfig.from_dict({"iters": 3, "lr_rate": 1.0})
    check_numbers(ContactRule(), strict=False, skip=("speed_axis",))  # the defaults pass
