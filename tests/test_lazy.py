"""The subpackages' curated names resolve lazily: each is the object its submodule defines, and importing one
submodule loads none of its siblings."""
from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest

PACKAGES = ("avatarposer.geometry", "avatarposer.data", "avatarposer.headset", "avatarposer.evaluate",
            "avatarposer.learn", "avatarposer.runtime", "sim_eval")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_exported_name_is_its_submodules_object(package):
    module = importlib.import_module(package)
    assert module.__all__ and module.__all__ == sorted(module._EXPORTS)
    for name, submodule in module._EXPORTS.items():
        assert getattr(module, name) is getattr(importlib.import_module(f"{package}.{submodule}"), name)
    with pytest.raises(AttributeError, match=f"module '{package}' has no attribute 'not_a_name'"):
        module.not_a_name  # noqa: B018


def test_importing_one_submodule_loads_no_sibling():
    code = ("import json, sys, avatarposer.data.motion; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('avatarposer.data.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    loaded = json.loads(out)
    assert "avatarposer.data.motion" in loaded
    assert not {"avatarposer.data.dataset", "avatarposer.data.retarget", "avatarposer.data.contact"} & set(loaded)
