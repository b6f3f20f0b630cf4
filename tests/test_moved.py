"""The old flat module names import for one release, with a DeprecationWarning naming the new place."""
from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from avatarposer._moved import MOVED


def test_every_old_name_warns_and_finds_its_names_in_the_new_modules():
    code = ("import importlib, warnings, json, sys\n"
            "from avatarposer._moved import MOVED\n"
            "out = {}\n"
            "for old, new in MOVED.items():\n"
            "    with warnings.catch_warnings(record=True) as caught:\n"
            "        warnings.simplefilter('always')\n"
            "        module = importlib.import_module(old)\n"
            "    names = [n for t in new for n in getattr(importlib.import_module(t), '__all__', ())]\n"
            "    out[old] = [[str(w.category.__name__), str(w.message)] for w in caught], "
            "all(getattr(module, n) is getattr(next(importlib.import_module(t) for t in new "
            "if hasattr(importlib.import_module(t), n)), n) for n in names)\n"
            "print(json.dumps(out))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    import json
    out = json.loads(result.stdout)
    assert set(out) == set(MOVED)
    for old, (caught, same) in out.items():
        assert [c for c, _ in caught] == ["DeprecationWarning"], (old, caught)
        assert all(new in caught[0][1] for new in MOVED[old]), caught
        assert same, old


def test_split_modules_forward_each_name_to_where_it_lives_now():
    with pytest.warns(DeprecationWarning, match=r"avatarposer\.model has moved to avatarposer\.learn\.networks"):
        old = importlib.import_module("avatarposer.model")
    from avatarposer.learn.checkpoint import load_checkpoint
    from avatarposer.learn.networks import CausalAvatarPoser
    from avatarposer.learn.predictor import Predictor
    assert (old.load_checkpoint, old.CausalAvatarPoser, old.Predictor) == (load_checkpoint, CausalAvatarPoser, Predictor)
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        old.not_a_name  # noqa: B018


def test_new_names_are_not_shadowed():
    """A moved module's new name is the real module (not the stand-in), and unknown old names do not import."""
    import avatarposer.geometry.rotations as rotations
    assert type(rotations).__name__ == "module" and rotations.__name__ == "avatarposer.geometry.rotations"
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("avatarposer.no_such_module")
