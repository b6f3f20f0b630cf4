"""Floor contact from the tracker log alone, with and without it (issue 19, item 4), on one core.

Each clip (the performer's own body) is written as the headset log at ``--rate`` Hz
(``demo.headset_log``, the README's CSV, read back), and predicted from that log alone, the way
``avatarposer demo --input log.csv`` does (``pipeline.predict_from_trackers``: calibration from the
log, 60 Hz network, result at the log's timestamps): once with floor contact (the default
``contact.ContactRule``), once with ``floor_contact=None``. Against the clip at the log's
timestamps, per clip:

* ``sole p10``: 10th percentile over frames of the lowest sole point of both feet
  (``contact.lowest_soles``) [cm], for the ground truth, without and with floor contact;
  ``toe p10``: the 10th percentile of both toe joints' heights (the tests' ``_toe_p10``) [cm];
* ``pen``: ground penetration, ``sim_eval`` ``penetration_mean_cm`` (lowest body point of the
  MuJoCo humanoid under z = 0, counted past 5 mm, mean over all frames) [cm], the same metric for
  the ground truth and both predictions; ``skate``: foot skating, ``foot_skate_speed_cm_s`` [cm/s]
  (whether planted feet stay planted; no bar);
* ``MPJPE`` [cm] and ``jitter`` [10^2 m/s^3] (``avatarposer.evaluate.metrics.sequence_metrics``), without
  and with floor contact, and their ratios.

Sets: Bandai's held-out contents (turning walks, raised hands: the shipped model saw no take of
them), CMU acRNN (salsa read at 60 fps), DeepMimic without acrobatics (no flips, cartwheel, roll,
crawl, get-ups, spin kick). Bars (issue 19 item 4), per set: sole p10 >= -1 cm on every clip;
penetration with contact <= the ground truth's + 0.2 cm on every clip; MPJPE with contact <= 1.02x
without, and jitter <= 1.2x without (ratios of the set's means; the worst clip is printed too).

    .venv/bin/python benchmarks/bench_floor_contact.py [--quick] [--seconds 15] [--rate 90] [--checkpoint default] [--sets Bandai ...]

``--quick``: 3 clips per set (about 1 min on one core); default 9-10 per set (about 2.5 min). Prints a
Markdown table per set and one PASS/FAIL line per bar and set, with its worst clip.
"""
from __future__ import annotations

import argparse
import os
import sys
import tarfile
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from avatarposer.data.contact import lowest_soles  # noqa: E402
from avatarposer.data.dataset import load_motion_file  # noqa: E402
from avatarposer.demo import headset_log  # noqa: E402
from avatarposer.headset.features import load_tracker_log, save_tracker_log  # noqa: E402
from avatarposer.evaluate.metrics import sequence_metrics  # noqa: E402
from avatarposer.learn.checkpoint import load_checkpoint  # noqa: E402
from avatarposer.data.motion import DEFAULT_FPS, Motion  # noqa: E402
from avatarposer.runtime.pipeline import predict_from_trackers  # noqa: E402
from avatarposer.headset.resample import motion_at_times  # noqa: E402
from sim_eval.metrics import plausibility_metrics  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
_HELD_OUT = [("walk-turn-left", "active"), ("walk-turn-left", "elderly"), ("walk-turn-right", "exhausted"),
             ("walk-turn-right", "feminine"), ("raise-up-both-hands", "masculine"), ("raise-up-both-hands", "normal"),
             ("raise-up-left-hand", "youthful"), ("raise-up-left-hand", "active"),
             ("raise-up-right-hand", "elderly"), ("raise-up-right-hand", "exhausted")]
# set -> (archive, source frame-rate overrides, default clips, --quick clips); clips are archive member tails.
SETS: dict[str, tuple[str, dict[str, float], list[str], list[str]]] = {
    "Bandai held-out contents": (
        "bandai-namco-research-motiondataset-2.tar.xz", {},
        [f"dataset-2_{c}_{s}_001.bvh" for c, s in _HELD_OUT],
        ["dataset-2_walk-turn-left_active_001.bvh", "dataset-2_walk-turn-right_feminine_001.bvh",
         "dataset-2_raise-up-right-hand_exhausted_001.bvh"]),
    "CMU acRNN": (
        "cmu-acrnn-bvh.tar.xz", {"salsa/": 60.0},
        ["salsa/01.bvh", "salsa/10.bvh", "salsa/20.bvh", "indian/04.bvh", "indian/08.bvh", "indian/14.bvh",
         "martial/03.bvh", "martial/05.bvh", "martial/09.bvh"],
        ["salsa/01.bvh", "indian/08.bvh", "martial/05.bvh"]),
    "DeepMimic non-acrobatic": (  # clips of at least 1.5 s: calibration from the log needs a 1 s window
        "deepmimic-motions.tar.xz", {},
        ["motions/long/humanoid3d_long_walk1.txt", "motions/long/humanoid3d_long_zombie.txt",
         "motions/long/humanoid3d_stealthy_walk0.txt", "motions/sie/sie_humanoid3d_run_forward08.txt",
         "motions/sie/sie_humanoid3d_run_left08.txt", "motions/sie/sie_humanoid3d_punch_forward00.txt",
         "motions/humanoid3d_punch.txt", "motions/humanoid3d_kick.txt", "motions/humanoid3d_dance_b.txt",
         "motions/humanoid3d_jump.txt"],
        ["motions/long/humanoid3d_long_walk1.txt", "motions/sie/sie_humanoid3d_run_forward08.txt",
         "motions/sie/sie_humanoid3d_punch_forward00.txt"]),
}
TOE_P10_BAR = -1.0  # [cm]
PENETRATION_MARGIN = 0.2  # [cm] over the ground truth's
MPJPE_RATIO_BAR = 1.02
JITTER_RATIO_BAR = 1.2


def extract(archive: Path, tails: list[str], folder: Path) -> dict[str, Path]:
    """The members of ``archive`` whose names end with ``/`` + a tail, extracted in one pass: tail -> file."""
    found = {}
    with tarfile.open(archive, "r:xz") as tar:
        for member in tar:
            tail = next((t for t in tails if member.name.endswith("/" + t)), None)
            if tail is not None and member.isfile():
                member.name = tail
                tar.extract(member, folder, filter="data")
                found[tail] = folder / tail
                if len(found) == len(tails):
                    break
    missing = sorted(set(tails) - set(found))
    if missing:
        raise FileNotFoundError(f"{archive}: no member ending with {missing}")
    return found


def cm_p10(values: np.ndarray) -> float:
    """[cm] 10th percentile of heights [m]."""
    return float(100 * np.percentile(values, 10))


def sole_p10(motion: Motion) -> float:
    """[cm] 10th percentile over frames of the lowest sole point of both feet."""
    return cm_p10(lowest_soles(*motion.forward_kinematics(), motion.rest_joints)[..., 2].min(1))


def toe_p10(motion: Motion) -> float:
    """[cm] 10th percentile of both toe joints' heights over all frames."""
    return cm_p10(motion.forward_kinematics()[0][:, [10, 11], 2])


def physics(motion: Motion) -> tuple[float, float]:
    """[cm] ``sim_eval`` ground penetration (``penetration_mean_cm``) and [cm/s] foot skating
    (``foot_skate_speed_cm_s``) of the motion."""
    p = plausibility_metrics(motion, dynamics=False)
    return float(p["penetration_mean_cm"]), float(p["foot_skate_speed_cm_s"])


def measure(predictor, gt: Motion, rate: float, folder: Path) -> dict[str, float]:
    """The per-clip numbers of the module docstring for one ground-truth clip."""
    log = folder / "trackers.csv"
    save_tracker_log(headset_log(gt, rate), log)
    signals = load_tracker_log(log)
    row: dict[str, float] = {}
    for key, rule in (("off", None), ("on", "default")):
        kwargs = {} if rule == "default" else {"floor_contact": None}
        result = predict_from_trackers(predictor, signals, **kwargs)
        if key == "off":
            truth = motion_at_times(gt, result.times)
            gt_pen, gt_skate = physics(truth)
            row.update(gt_sole=sole_p10(truth), gt_pen=gt_pen, gt_skate=gt_skate, frames=truth.num_frames)
        m = sequence_metrics(result.motion, truth)
        pen, skate = physics(result.motion)
        row.update({f"sole_{key}": sole_p10(result.motion), f"pen_{key}": pen, f"skate_{key}": skate,
                    f"mpjpe_{key}": m["mpjpe"], f"jitter_{key}": m["jitter"]})
        if key == "on":
            row["toe_on"] = toe_p10(result.motion)
    return row


COLUMNS = [("frames", "frames", "d"), ("gt_sole", "GT sole p10", ".2f"), ("sole_off", "sole p10 off", ".2f"),
           ("sole_on", "sole p10 on", ".2f"), ("toe_on", "toe p10 on", ".2f"), ("gt_pen", "GT pen", ".3f"),
           ("pen_off", "pen off", ".3f"), ("pen_on", "pen on", ".3f"), ("gt_skate", "GT skate", ".1f"),
           ("skate_off", "skate off", ".1f"), ("skate_on", "skate on", ".1f"), ("mpjpe_off", "MPJPE off", ".2f"),
           ("mpjpe_on", "MPJPE on", ".2f"), ("mpjpe_ratio", "MPJPE ratio", ".3f"), ("jitter_off", "jitter off", ".2f"),
           ("jitter_on", "jitter on", ".2f"), ("jitter_ratio", "jitter ratio", ".2f")]


def table(rows: dict[str, dict[str, float]]) -> str:
    """Markdown table: one line per clip, then the mean."""
    for r in rows.values():
        r["mpjpe_ratio"], r["jitter_ratio"] = r["mpjpe_on"] / r["mpjpe_off"], r["jitter_on"] / r["jitter_off"]
    mean = {k: float(np.mean([r[k] for r in rows.values()])) for k, _, _ in COLUMNS}
    mean["mpjpe_ratio"], mean["jitter_ratio"] = mean["mpjpe_on"] / mean["mpjpe_off"], mean["jitter_on"] / mean["jitter_off"]
    mean["frames"] = int(sum(r["frames"] for r in rows.values()))
    lines = ["| clip | " + " | ".join(h for _, h, _ in COLUMNS) + " |", "|---|" + "---:|" * len(COLUMNS)]
    for name, r in [*rows.items(), ("**mean** (ratios of means)", mean)]:
        lines.append(f"| {name} | " + " | ".join(format(int(r[k]) if f == "d" else r[k], f) for k, _, f in COLUMNS) + " |")
    return "\n".join(lines)


def bars(rows: dict[str, dict[str, float]]) -> list[tuple[str, bool, str]]:
    """(bar, passed, detail) for the four bars of issue 19 item 4 on one set."""
    def worst(key):
        return max(rows, key=key)
    out = []
    w = worst(lambda n: -rows[n]["sole_on"])
    out.append((f"sole p10 >= {TOE_P10_BAR:g} cm on every clip", all(r["sole_on"] >= TOE_P10_BAR for r in rows.values()),
                f"lowest {rows[w]['sole_on']:.2f} cm ({w})"))
    w = worst(lambda n: rows[n]["pen_on"] - rows[n]["gt_pen"])
    excess = [r["pen_on"] - r["gt_pen"] for r in rows.values()]
    out.append((f"penetration <= GT + {PENETRATION_MARGIN:g} cm on every clip", max(excess) <= PENETRATION_MARGIN,
                f"worst {rows[w]['pen_on']:.3f} vs GT {rows[w]['gt_pen']:.3f} cm ({w})"))
    for key, bar, unit in (("mpjpe", MPJPE_RATIO_BAR, "MPJPE"), ("jitter", JITTER_RATIO_BAR, "jitter")):
        ratio = np.mean([r[f"{key}_on"] for r in rows.values()]) / np.mean([r[f"{key}_off"] for r in rows.values()])
        w = worst(lambda n: rows[n][f"{key}_ratio"])
        out.append((f"{unit} on / off <= {bar:g} (set means)", ratio <= bar,
                    f"{ratio:.3f}; worst clip {rows[w][f'{key}_ratio']:.3f} ({w})"))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 clips per set")
    parser.add_argument("--seconds", type=float, default=15.0, help="at most this much of each clip [s]")
    parser.add_argument("--rate", type=float, default=90.0, help="headset log rate [Hz]")
    parser.add_argument("--checkpoint", default="default")
    parser.add_argument("--data", type=Path, default=DATA, help="folder of the three archives (../shared/data)")
    parser.add_argument("--sets", nargs="+", metavar="WORD", help="only the sets whose name holds one of these "
                        "words (e.g. Bandai CMU DeepMimic); default all three")
    args = parser.parse_args()
    torch.set_num_threads(1)
    predictor = load_checkpoint(args.checkpoint)
    start = time.perf_counter()
    results: dict[str, dict[str, dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for set_name, (archive, fps_in, clips, quick) in SETS.items():
            if args.sets and not any(word.lower() in set_name.lower() for word in args.sets):
                continue
            tails = quick if args.quick else clips
            folder = Path(tmp) / set_name.split()[0]
            files = extract(args.data / archive, tails, folder)
            results[set_name] = {}
            for tail in tails:
                rate = next((fps for pattern, fps in fps_in.items() if tail.startswith(pattern)), None)
                gt = load_motion_file(files[tail], DEFAULT_FPS, fps_in=rate)
                gt = gt.slice(0, min(gt.num_frames, int(round(args.seconds * gt.fps))))
                name = Path(tail).stem.removeprefix("dataset-2_").removeprefix("sie_").removeprefix("humanoid3d_")
                name = f"{Path(tail).parent.name}/{name}" if set_name == "CMU acRNN" else name
                row = measure(predictor, gt, args.rate, Path(tmp))
                results[set_name][name] = row
                print(f"  {set_name}: {name} {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)
    print(f"Tracker log alone at {args.rate:g} Hz (calibrated from the log), at most {args.seconds:g} s per clip, "
          f"checkpoint {args.checkpoint}; off = floor_contact=None, on = the default ContactRule. Heights and "
          "penetration in cm, MPJPE cm, jitter 10^2 m/s^3.\n")
    failed = 0
    for set_name, rows in results.items():
        print(f"### {set_name} ({len(rows)} clips)\n\n{table(rows)}\n")
    print("### Bars (issue 19 item 4)\n")
    for set_name, rows in results.items():
        for bar, passed, detail in bars(rows):
            failed += not passed
            print(f"{'PASS' if passed else 'FAIL'}  {set_name}: {bar}: {detail}")
    print(f"\n{failed} bar(s) failed; {time.perf_counter() - start:.0f} s on {torch.get_num_threads()} thread")


if __name__ == "__main__":
    main()
