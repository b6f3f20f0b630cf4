"""The argparse types of every number on the command line.

Each numeric flag of every subcommand is parsed by one of these (a :class:`Number`), so a
value outside its range -- 0, a negative count, NaN, inf, 1e9 -- is an argparse error
(``avatarposer CMD: error: argument --rate: must be a finite number in [1, 1000] Hz, got '0'``,
exit status 2) before any work starts. Ranges come from physics and the library
(``skeleton.FPS_RANGE``, ...); where 0 has a meaning (``--threads 0``: no pool; ``--port 0``:
any free port) the type admits it and the flag's help says what it means.
"""
from __future__ import annotations

import argparse
import math
import os

from ..errors import AvatarPoserError
from ..geometry.skeleton import clip_text

MAX_SEED = 2**32 - 1  # numpy's legacy seeding and most RNGs take 32-bit seeds
# Processes or threads of one command: more than 4 per core only adds switching (at least 4, at most 64).
MAX_PROCESSES = max(4, min(64, 4 * (os.cpu_count() or 1)))
# The tracker's rollout threads by default: one per core (mujoco.rollout; the results do not depend on it, and
# on this quiet 2-core machine 2 threads track a walk in 24.4 wall s per simulated s against 47.6 on one).
ROLLOUT_THREADS = min(os.cpu_count() or 1, 8)
MAX_COUNT = 10**9  # steps, sequences and other counts: a billion is beyond any run of this project
MAX_MINUTES = 30 * 24 * 60.0  # [min] wall-clock budgets: 30 days
_MAX_SHOWN = 24  # about this many characters of a rejected value are echoed in the error


def _shown(text: str) -> str:
    return repr(clip_text(text, _MAX_SHOWN))


def _g(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


class Number:
    """An argparse ``type``: a finite int or float within ``low``..``high`` (``None``: unbounded).

    ``low_open``/``high_open`` exclude the ends; ``multiple`` (ints) requires a multiple of it;
    ``values`` (ints), when given, are the only ones accepted; ``unit`` is shown in the error. Calling it on the flag's text returns the number or raises
    ``argparse.ArgumentTypeError`` with a one-line message naming the range and the value (cut by
    ``skeleton.clip_text`` when long).
    """

    def __init__(self, kind: type, low: float | None, high: float | None, *, low_open: bool = False,
                 high_open: bool = False, multiple: int = 1, values: tuple[int, ...] = (), unit: str = ""):
        if kind not in (int, float):
            raise AvatarPoserError(f"Number kind must be int or float, got {kind!r}")
        self.kind, self.low, self.high = kind, low, high
        self.low_open, self.high_open, self.multiple, self.unit = low_open, high_open, multiple, unit
        self.values = tuple(values)
        self.__name__ = self.describe()  # argparse names the type by it

    def describe(self) -> str:
        """The accepted values in words, e.g. 'a finite number in (0, 600] s'."""
        if self.values:
            return "one of " + ", ".join(map(str, self.values))
        what = "an integer" if self.kind is int else "a finite number"
        if self.multiple != 1:
            what = "an even integer" if self.multiple == 2 else f"an integer multiple of {self.multiple}"
        if self.low is None and self.high is None:
            where = ""
        elif self.high is None:
            where = f" {'>' if self.low_open else '>='} {_g(self.low)}"
        elif self.low is None:
            where = f" {'<' if self.high_open else '<='} {_g(self.high)}"
        else:
            where = (f" in {'(' if self.low_open else '['}{_g(self.low)}, {_g(self.high)}"
                     f"{')' if self.high_open else ']'}")
        return what + where + (f" {self.unit}" if self.unit else "")

    def accepts(self, value: float) -> bool:
        """Whether ``value`` (a number) is in the range."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.kind is int and not isinstance(value, int):
            return False
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            return False
        if self.values:
            return value in self.values
        return self.kind is float or value % self.multiple == 0

    def __call__(self, text: str) -> int | float:
        try:
            value = self.kind(text.strip()) if isinstance(text, str) else self.kind(text)
        except (TypeError, ValueError):  # int('1e9'), float('x'), an int of more than 4300 digits
            value = None
        if value is None or not self.accepts(value):
            raise argparse.ArgumentTypeError(f"must be {self.describe()}, got {_shown(str(text))}")
        return value

    def __repr__(self) -> str:
        return f"Number({self.describe()!r})"


def positive_float(high: float | None = None, unit: str = "") -> Number:
    """A finite float > 0 (and <= ``high``)."""
    return Number(float, 0.0, high, low_open=True, unit=unit)


def non_negative_float(high: float | None = None, unit: str = "") -> Number:
    """A finite float >= 0 (and <= ``high``)."""
    return Number(float, 0.0, high, unit=unit)


def float_in(low: float, high: float, unit: str = "") -> Number:
    """A finite float in [``low``, ``high``]."""
    return Number(float, low, high, unit=unit)


def positive_int(high: int, low: int = 1) -> Number:
    """An int in [``low``, ``high``] (``low`` >= 1)."""
    if low < 1:
        raise AvatarPoserError(f"positive_int needs low >= 1, got {low}")
    return Number(int, low, high)


def non_negative_int(high: int) -> Number:
    """An int in [0, ``high``]; the flag's help says what 0 means."""
    return Number(int, 0, high)


def even_int(low: int, high: int, unit: str = "") -> Number:
    """An even int in [``low``, ``high``] (e.g. video frame sizes)."""
    return Number(int, low, high, multiple=2, unit=unit)


def one_of(*values: int) -> Number:
    """One of the ints ``values`` (pass them as argparse ``choices`` too, for the usage line)."""
    return Number(int, min(values), max(values), values=values)


def port(allow_zero: bool = False) -> Number:
    """A TCP/UDP port in 1-65535, or 0-65535 with ``allow_zero`` (0: the OS picks a free one)."""
    return Number(int, 0 if allow_zero else 1, 65535)


def fraction(*, low_open: bool = False, high_open: bool = False) -> Number:
    """A probability or share in [0, 1] (either end excluded on request)."""
    return Number(float, 0.0, 1.0, low_open=low_open, high_open=high_open)


def seed() -> Number:
    """A random seed: an int in [0, ``MAX_SEED``]."""
    return Number(int, 0, MAX_SEED)
