"""The old flat module names (``avatarposer.model``, ``avatarposer.calibration``, ...), kept for one release.

Each old name imports, with a ``DeprecationWarning`` naming the new place, a stand-in module that looks
its attributes up in the new module(s): ``from avatarposer.model import load_checkpoint`` still works and
finds :func:`avatarposer.learn.checkpoint.load_checkpoint`. Installed by ``avatarposer/__init__.py``; nothing
is imported until an old name is.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings

# old module -> the module(s) that now hold its names, searched in order
MOVED: dict[str, tuple[str, ...]] = {
    **{f"avatarposer.{name}": (f"avatarposer.geometry.{name}",)
       for name in ("rotations", "splines", "skeleton", "fk", "heading", "ik")},
    **{f"avatarposer.{name}": (f"avatarposer.data.{name}",)
       for name in ("npz", "safe_pickle", "motion", "body_model", "bvh", "amass", "deepmimic", "retarget", "floor",
                    "contact", "dataset", "synthetic", "augment")},
    **{f"avatarposer.{name}": (f"avatarposer.headset.{name}",) for name in ("devices", "features", "resample")},
    "avatarposer.calibration": ("avatarposer.headset.calibration", "avatarposer.headset.offsets",
                                "avatarposer.evaluate.ground_truth"),
    **{f"avatarposer.{name}": (f"avatarposer.evaluate.{name}",) for name in ("metrics", "baselines", "protocols")},
    "avatarposer.model": ("avatarposer.learn.networks", "avatarposer.learn.checkpoint",
                          "avatarposer.learn.predictor"),
    **{f"avatarposer.{name}": (f"avatarposer.learn.{name}",) for name in ("onnx_step", "train")},
    **{f"avatarposer.{name}": (f"avatarposer.runtime.{name}",) for name in ("streaming", "pipeline")},
}


class _Forwarding(types.ModuleType):
    """An old module name: attribute reads go to the first new module that has the name."""

    def __init__(self, name: str, targets: tuple[str, ...]):
        super().__init__(name, f"Moved to {', '.join(targets)}.")
        self.__dict__["_targets"] = targets

    def __getattr__(self, attr: str):
        for target in self.__dict__["_targets"]:
            module = importlib.import_module(target)
            if hasattr(module, attr):
                return getattr(module, attr)
        raise AttributeError(f"module {self.__name__!r} (moved to {', '.join(self._targets)}) has no attribute {attr!r}")

    def __dir__(self):
        return sorted({n for t in self._targets for n in dir(importlib.import_module(t))})


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the old names of :data:`MOVED` (and nothing else)."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):
        targets = MOVED[spec.name]
        warnings.warn(f"{spec.name} has moved to {' / '.join(targets)}; the old name goes in the next release",
                      DeprecationWarning, stacklevel=2)
        return _Forwarding(spec.name, targets)

    def exec_module(self, module):
        pass


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(finder, _MovedFinder) for finder in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
