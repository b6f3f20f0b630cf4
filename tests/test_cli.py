import argparse
import importlib
import subprocess
import sys
import types

import numpy as np
import pytest

from avatarposer import cli
from avatarposer.headset.features import TrackerLogError
from avatarposer.learn.predictor import check_body_scale


@pytest.fixture
def failing_command(monkeypatch):
    """An ``avatarposer fail`` command whose run_command calls the function the test sets."""
    module = types.ModuleType("fake_failing_command")
    module.configure_parser = lambda parser: None
    module.action = lambda: 0
    module.run_command = lambda args: module.action()
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(cli.COMMANDS, "fail", (module.__name__, "a command that fails"))
    return module


def _raise(exc):
    def action():
        raise exc
    return action


@pytest.mark.parametrize("action", [
    _raise(TrackerLogError("log.csv: time must strictly increase")),
    _raise(FileNotFoundError("absent.npz: no such motion file")),
    lambda: check_body_scale(10.0),  # the project's own argument check: an AvatarPoserError
], ids=["typed", "missing-file", "project-check"])
def test_user_errors_are_one_line_and_exit_2(failing_command, action, capsys):
    failing_command.action = action
    assert cli.main(["fail"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("avatarposer fail: error: ") and err.count("\n") == 1


@pytest.mark.parametrize("action, error", [
    (lambda: {}["missing_key"], KeyError),
    (lambda: np.zeros(3).reshape(2), ValueError),  # raised inside numpy: a bug, not the user's input
    (lambda: 1 / 0, ZeroDivisionError),
], ids=["key-error", "numpy-value-error", "other"])
def test_bugs_keep_their_traceback(failing_command, action, error):
    failing_command.action = action
    with pytest.raises(error):
        cli.main(["fail"])


def test_every_command_lives_in_the_cli_layer_and_builds_its_parser():
    for name, (module_name, _) in cli.COMMANDS.items():
        assert module_name == f"avatarposer.cli.{name.replace('-', '_')}", (name, module_name)  # one module each
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"avatarposer {name}")
        module.configure_parser(parser)
        assert parser.format_help().startswith(f"usage: avatarposer {name}"), name
        assert callable(module.run_command), name


@pytest.mark.slow
def test_only_the_chosen_command_is_imported():
    """``avatarposer data ...`` loads neither MuJoCo nor sim_eval nor mjcf."""
    code = ("import sys; from avatarposer.cli import main\n"
            "try:\n    main(['data', 'build', '--help'])\nexcept SystemExit as exc:\n    assert exc.code == 0\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('mujoco', 'sim_eval', 'mjcf')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "[]"


def test_every_error_the_project_raises_on_input_is_an_avatarposer_error():
    """One error root: every ValueError class the packages define derives from AvatarPoserError, and no module
    raises a bare ValueError (which the command line would show as a bug, with its traceback)."""
    import pkgutil
    import re
    from pathlib import Path

    from avatarposer.errors import AvatarPoserError

    bare = []
    for package in ("avatarposer", "mjcf", "sim_eval"):
        root = Path(importlib.import_module(package).__file__).parent
        for info in pkgutil.walk_packages([str(root)], prefix=f"{package}."):
            if info.name.endswith("__main__"):
                continue
            module = importlib.import_module(info.name)
            for value in vars(module).values():
                if isinstance(value, type) and issubclass(value, ValueError) and value.__module__ == info.name:
                    assert issubclass(value, AvatarPoserError), value
        bare += [f"{p}:{n}" for p in root.rglob("*.py") for n, line in enumerate(p.read_text().splitlines(), 1)
                 if re.search(r"raise ValueError\(", line)]
    assert not bare, bare
