"""Train an AvatarPoser network on Motion files: ``avatarposer train --data DIR --out RUN``.

One page, top to bottom: a config, the data in memory, the loss, the loop.

* Data: ``DIR/train.txt`` lists 60 fps Motion ``.npz`` files (relative to
  DIR). The local rotations and translations of every frame are held in torch
  tensors; each step samples random (augmented) windows of ``window`` frames
  and computes their features and target 6D rotations.
* Loss (AvatarPoser, Sec. 3.3): L1 of the 21 local 6D rotations +
  ``orientation_weight`` x L1 of the global-orientation 6D + L1 of the FK joint
  positions (root at the rest pelvis, no translation). The faithful model is
  supervised on each window's last frame, the default causal model on every
  frame.
* Distillation (``--teacher CKPT``, e.g. a shallower streaming student with
  ``--layers 1 --init default``): the same three terms against the teacher's
  predicted rotations of the same windows are added, times ``distill_weight``.
* Devices (``--device auto|cpu|cuda|mps``, :func:`~avatarposer.learn.predictor.resolve_device`):
  the data stay on the CPU, where windows are sampled and augmented (``data/augment.py``
  is CPU code, and the windows of a seed are then the same on every device); each
  batch moves to the device. The network runs under bfloat16 autocast on CPUs with native bf16
  (AVX512-BF16, AMX) and on CUDA GPUs with bf16, in float32 elsewhere (AVX2 CPUs, MPS).
* Several processes (``torchrun --nproc_per_node N -m avatarposer train ...``):
  DistributedDataParallel, one process per GPU (NCCL) or CPU process (gloo).
  ``batch_size`` is per process: a step trains on ``batch_size x N`` windows
  (:func:`window_starts`), gradients are averaged over the processes, rank 0
  writes the checkpoint and logs.
* Randomness is a function of (seed, step, rank): window starts, augmentation
  and dropout are drawn from generators seeded per step, so ``--resume`` gives
  the weights of an uninterrupted run (with an ``iters`` budget), on any device.
* Output in RUN: ``ckpt.pt`` (model args, weights, config, step, optimizer
  state; written atomically every ``checkpoint_minutes`` and at the end),
  ``log.csv`` (step, loss terms, validation loss and MPJPE, learning rate, time)
  and TensorBoard scalars of the same (``tensorboard --logdir RUN``).
  ``--resume`` continues a killed run from ``ckpt.pt`` with its saved config.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import io
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import distributed as dist, nn
from torch.nn import functional as F
from torch.nn.parallel import DistributedDataParallel

from ..atomic import atomic_path, write_text
from ..config import config_from_dict
from ..data.augment import (Augmentation, NONE as NO_AUGMENTATION, corrupt_trackers, curve_path, interpolate_windows,
                            mirror, rotate_heading, scale_bodies, time_warp)
from ..data.dataset import read_dataset_list
from ..data.motion import DEFAULT_FPS, Motion
from ..errors import AvatarPoserError
from ..evaluate.ground_truth import measure_standing_head_height
from ..evaluate.metrics import METRES_TO_CM
from ..geometry.fk import forward_kinematics
from ..geometry.rotations import matrix_to_rot6d, rot6d_to_matrix
from ..geometry.skeleton import HEAD, NUM_JOINTS
from ..headset.features import tracked_joints, tracker_features
from .checkpoint import CheckpointError, checkpoint_state, read_checkpoint
from .networks import MODEL_NAMES, WINDOW, CausalAvatarPoser, build_model, canonicalize_features
from .predictor import DEVICES, resolve_device

# Ablations of the paper (Sec. 4.3) as config overrides; "no IK" is ``eval --ik none``.
ABLATIONS: dict[str, dict] = {"no-stabilizer": {"stabilizer": False}, "no-fk-loss": {"position_weight": 0.0},
                              "regress-pelvis": {"regress_pelvis": True}}
LOG_COLUMNS = ("step", "loss", "rotation", "orientation", "position", "distill", "val_loss", "val_mpjpe_cm", "lr",
               "elapsed_s")
NORMALIZATION_BATCHES = (64, 32)  # training windows for the default model's feature mean and std: 64 draws of 32
CHECKPOINT_FILE = "ckpt.pt"  # in the run folder
RESUMABLE = ("threads", "device", "checkpoint_minutes", "log_every")  # config keys a resumed run may change


@dataclasses.dataclass
class TrainConfig:
    """Everything a run depends on; saved in every checkpoint. Defaults: the faithful AvatarPoser."""

    data: str = ""                      # dataset folder with train.txt (and test.txt for val_loss)
    train_split: str = "train"          # DIR/<train_split>.txt: the training clips (e.g. train_without_<dataset>)
    val_split: str = "test"             # DIR/<val_split>.txt: the validation clips, where the list exists
    init: str = ""                      # start from these weights ('default' or a checkpoint of the same network)
    out: str = ""                       # run folder
    model: str = "avatarposer"          # 'avatarposer' (faithful) or 'default' (causal)
    inputs: int = 3                     # trackers: 3 (head, wrists) or 4 (+ pelvis)
    minutes: float = 0.0                # wall-clock training budget, 0 = no limit
    iters: int = 0                      # step budget, 0 = no limit (at least one budget is needed)
    threads: int = 1                    # torch CPU threads (per process)
    device: str = "auto"                # 'auto', 'cpu', 'cuda', 'mps' (under torchrun: cuda:LOCAL_RANK or the CPU)
    batch_size: int = 256               # windows per step and process
    window: int = WINDOW                # frames per sample
    lr: float = 1e-4
    schedule: str = "step"              # 'step': x0.5 every lr_step_iters; 'cosine': warmup, then to lr/10 over the budget
    lr_step_iters: int = 20000
    warmup_iters: int = 0
    orientation_weight: float = 0.05    # λ_ori: 0.05 in the paper (the official code used 0.02)
    position_weight: float = 1.0        # weight of the FK joint-position loss (ablation "no FK loss": 0)
    stabilizer: bool = True             # default model only; False = ablation "no Stabilizer" (root from the head)
    regress_pelvis: bool = False        # default model only; True = ablation "regress the pelvis position"
    layers: int = 0                     # default model only: transformer blocks, 0 = the network's 3 (1: a student)
    teacher: str = ""                   # distil from this causal checkpoint ('default' or a file); '' = none
    distill_weight: float = 1.0         # weight of the loss against the teacher's poses (with a teacher)
    grad_clip: float = 0.0              # max gradient norm, 0 = off
    seed: int = 0
    checkpoint_minutes: float = 5.0
    log_every: int = 10                 # steps between log rows
    val_windows: int = 256              # test windows for val_loss at each checkpoint (0 = none)
    bf16: bool = True                   # bfloat16 autocast where the hardware has it (train.autocast)
    augment: bool = False               # training-time augmentation (avatarposer/data/augment.py; default model: on)

    def __post_init__(self):
        if self.model not in MODEL_NAMES:
            raise AvatarPoserError(f"unknown model {self.model!r}; choose one of {', '.join(MODEL_NAMES)}")
        if self.inputs not in (3, 4):
            raise AvatarPoserError(f"inputs must be 3 or 4, got {self.inputs}")
        if self.schedule not in ("step", "cosine"):
            raise AvatarPoserError(f"schedule must be 'step' or 'cosine', got {self.schedule!r}")
        if self.minutes <= 0 and self.iters <= 0:
            raise AvatarPoserError("give a training budget: minutes > 0 or iters > 0")
        if self.model != "default" and (not self.stabilizer or self.regress_pelvis or self.layers or self.teacher):
            raise AvatarPoserError("the no-stabilizer and regress-pelvis ablations, --layers and --teacher need "
                                   "--model default")
        if self.layers < 0 or self.distill_weight < 0:
            raise AvatarPoserError(f"layers and distill_weight must be >= 0, got {self.layers} and "
                                   f"{self.distill_weight}")
        if self.window < 2 or self.batch_size < 1:
            raise AvatarPoserError(f"window must be >= 2 and batch_size >= 1, got {self.window} and {self.batch_size}")
        if self.device.split(":")[0] not in DEVICES:
            raise AvatarPoserError(f"unknown device {self.device!r}; choose one of {', '.join(DEVICES)}")
        if self.checkpoint_minutes <= 0 or self.log_every < 1:
            raise AvatarPoserError(f"checkpoint_minutes must be > 0 and log_every >= 1, got {self.checkpoint_minutes} "
                                   f"and {self.log_every}")

    @classmethod
    def for_model(cls, model: str, **overrides) -> "TrainConfig":
        """The preset for ``model`` ('avatarposer': the paper's; 'default': tuned for the causal network), then ``overrides``."""
        preset = {}
        if model == "default":  # every frame is a target: shorter batches, more steps, a higher rate
            preset = dict(batch_size=32, window=2 * WINDOW, lr=1e-3, schedule="cosine", warmup_iters=100,
                          orientation_weight=0.05, grad_clip=1.0, augment=True)
        return cls.from_dict({"model": model, **preset, **overrides})

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        """Build from a dict, rejecting keys that are not config fields (``config.config_from_dict``)."""
        return config_from_dict(cls, values)


def resume_config(out: str | Path, minutes: float = 0.0, iters: int = 0, **runtime) -> TrainConfig:
    """The config saved in the run folder ``out``'s checkpoint with a new budget (``minutes``, ``iters``:
    the run stops when its total reaches them) and new ``runtime`` settings (keys of ``RESUMABLE``).

    Raises FileNotFoundError when ``out`` has no checkpoint, ValueError for a key not in ``RESUMABLE``.
    """
    ckpt_path = Path(out) / CHECKPOINT_FILE
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"{ckpt_path}: nothing to resume")
    fixed = sorted(set(runtime) - set(RESUMABLE))
    if fixed:
        raise AvatarPoserError(f"{fixed}: a resumed run keeps these settings of its checkpoint; it may change "
                               f"{', '.join(RESUMABLE)}")
    saved = read_checkpoint(ckpt_path).get("config")  # CheckpointError for a file it refuses
    if not isinstance(saved, dict):
        raise CheckpointError(f"{ckpt_path}: not a training checkpoint (no config dict); nothing to resume")
    return TrainConfig.from_dict({**saved, "minutes": minutes, "iters": iters, **runtime})


# ------------------------------------------------------------------ data ---

class MotionWindows:
    """All frames of a split in memory, sampled as random (augmented) windows that stay inside one clip.

    Attributes:
        quats: (N,22,4) float32 local rotations, wxyz, sign-continuous along each clip (clips concatenated).
        trans: (N,3) float32 [m] AMASS ``trans`` of the same frames.
        rest: (C,22,3) float32 rest joints of each clip; ``clip`` (N,) the clip of each row.
        starts: (S,) rows where an unwarped window of ``window + 1`` frames fits in its clip; a warped
            window that would run past its clip's last row (``last``, per clip) is slowed to fit.
    """

    def __init__(self, data_dir: str | Path, split: str, num_inputs: int, window: int,
                 augmentation: Augmentation = NO_AUGMENTATION):
        data_dir = Path(data_dir)
        listing = data_dir / f"{split}.txt"
        if not listing.is_file():
            raise FileNotFoundError(f"{listing}: no {split} split (expected a list of motion files relative to {data_dir})")
        names = [p.relative_to(data_dir) for p in read_dataset_list(data_dir, split)]  # DatasetError for a bad list
        span = NO_AUGMENTATION.max_span(window + 1)
        quats, trans, rest, clip, starts, last, offset = [], [], [], [], [], [], 0
        for name in names:
            motion = Motion.load(data_dir / name)
            if abs(motion.fps - DEFAULT_FPS) > 1e-6:
                raise AvatarPoserError(f"{data_dir / name}: training needs {DEFAULT_FPS:g} fps motions, got "
                                       f"{motion.fps:g}")
            if motion.num_frames < span:
                continue
            q = Rotation.from_rotvec(motion.poses.reshape(-1, 3)).as_quat().reshape(-1, NUM_JOINTS, 4)[..., [3, 0, 1, 2]]
            flips = np.cumprod(np.sign(np.sum(q[1:] * q[:-1], -1) + 1e-12), 0)  # nlerp needs neighbours in one hemisphere
            q[1:] *= flips[..., None]
            quats.append(torch.as_tensor(q, dtype=torch.float32))
            trans.append(torch.as_tensor(motion.trans, dtype=torch.float32))
            rest.append(torch.as_tensor(motion.rest_joints, dtype=torch.float32))
            n = motion.num_frames
            clip.append(torch.full((n,), len(rest) - 1))
            starts.append(offset + torch.arange(n - span + 1))
            offset += n
            last.append(offset - 1)
        if not quats:
            raise AvatarPoserError(f"{listing}: no motion with at least {span} frames among {len(names)} listed")
        self.window, self.num_inputs, self.augmentation = window, num_inputs, augmentation
        self.joints = list(tracked_joints(num_inputs))
        self.quats, self.trans = torch.cat(quats), torch.cat(trans)
        self.rest, self.clip, self.starts = torch.stack(rest), torch.cat(clip), torch.cat(starts)
        self.last = torch.tensor(last)
        self.num_clips, self.num_listed, self.names = len(rest), len(names), names

    @property
    def num_frames(self) -> int:
        return len(self.quats)

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Random windows: features (B,W,18K), target 6D (B,W,22,6), rest joints (B,22,3) at the input's scale.

        Each window is ``window + 1`` frames (the first only gives the features' velocities),
        augmented by ``self.augmentation`` (:mod:`avatarposer.data.augment`).
        """
        return self.windows(self.starts[torch.randint(len(self.starts), (batch_size,), generator=generator)], generator)

    def windows(self, first: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`sample` for the windows that start at rows ``first`` (B,) (from ``starts``), on the CPU."""
        aug, frames, batch_size = self.augmentation, self.window + 1, len(first)
        offsets = time_warp(batch_size, frames, aug, generator)
        room = (self.last[self.clip[first]] - first - 1).float()  # the last offset may reach this row
        offsets = offsets * (room / offsets[:, -1]).clamp(max=1.0)[:, None]
        local, trans = interpolate_windows(self.quats, self.trans, first, offsets)
        rest = self.rest[self.clip[first]]
        if aug.mirror:
            local, trans, rest = mirror(local, trans, rest, torch.rand(batch_size, generator=generator) < aug.mirror)
        if aug.turn:
            rate = aug.turn_rate * (2 * torch.rand(batch_size, generator=generator) - 1)
            rate = rate * (torch.rand(batch_size, generator=generator) < aug.turn)
            local, trans = curve_path(local, trans, rest, rate, DEFAULT_FPS)
        if aug.heading:
            local, trans = rotate_heading(local, trans, rest, 2 * math.pi * torch.rand(batch_size, generator=generator))
        rest, trans, head_ratio = scale_bodies(rest, trans, aug, generator)
        pos, rot = forward_kinematics(local, trans, rest[:, None])
        rotations, positions = corrupt_trackers(rot[:, :, self.joints], pos[:, :, self.joints], aug, generator)
        body_scale = head_ratio * (1 + aug.scale_error * torch.randn(batch_size, generator=generator))
        features = tracker_features(rotations, positions / body_scale[:, None, None, None])
        return features.float(), matrix_to_rot6d(local[:, 1:]).float(), (rest / body_scale[:, None, None]).float()


# ------------------------------------------------------------------ loss ---

LOSS_TERMS = ("rotation", "orientation", "position", "distill")  # logged with the loss


class _Poses(nn.Module):
    """A network's root 6D, body 6D and regressed pelvis (or None) from one forward call.

    DistributedDataParallel averages the gradients of what its forward computes, so training
    wraps this module, not the network (whose ``forward`` leaves out the pelvis).
    """

    def __init__(self, network: nn.Module):
        super().__init__()
        self.network = network

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        if self.network.per_frame:
            return self.network.forward_with_pelvis(features)
        return (*self.network(features), None)


@functools.cache
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU runs bfloat16 matmuls natively (AVX512-BF16 or AMX, as oneDNN reports).

    Without them (AVX2 machines, for example), bf16 autocast is emulated: about 11x slower than
    float32 for the faithful network's encoder, measured on a 2-core AMD EPYC.
    """
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def autocast(device: torch.device, bf16: bool = True) -> contextlib.AbstractContextManager:
    """bfloat16 autocast on ``device`` where it is supported and fast: CPUs with native bf16
    (:func:`cpu_has_fast_bf16`), and CUDA GPUs with bf16 (Ampere and newer). Elsewhere (other CPUs,
    MPS, meta) nothing: float32."""
    fast = cpu_has_fast_bf16() if device.type == "cpu" else device.type == "cuda" and torch.cuda.is_bf16_supported()
    if bf16 and fast:
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _pose_terms(pred6d: torch.Tensor, target6d: torch.Tensor, rest: torch.Tensor, pred_pos: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """L1 of the body 6D, of the root 6D and of the FK joints [m] of ``pred6d`` against ``target6d`` (...,22,6),
    and the target's FK joints (...,22,3) (root at the rest pelvis; ``pred_pos``: the prediction's)."""
    zero = torch.zeros(target6d.shape[:-2] + (3,), dtype=target6d.dtype, device=target6d.device)
    target_pos, _ = forward_kinematics(rot6d_to_matrix(target6d), zero, rest)
    return (F.l1_loss(pred6d[..., 1:, :], target6d[..., 1:, :]), F.l1_loss(pred6d[..., 0, :], target6d[..., 0, :]),
            F.l1_loss(pred_pos, target_pos), target_pos)


def pose_loss(model: nn.Module, features: torch.Tensor, rot6d: torch.Tensor, rest: torch.Tensor,
              orientation_weight: float, bf16: bool = False, position_weight: float = 1.0,
              teacher: nn.Module | None = None, distill_weight: float = 1.0
              ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """AvatarPoser loss of a batch, computed on the batch's device.

    Args:
        model: a network (``build_model``) on that device, or ``DistributedDataParallel(_Poses(network))``.
        features (B,W,18K), rot6d (B,W,22,6), rest (B,22,3): a batch of :meth:`MotionWindows.sample`.
        teacher: a causal network (on that device, frozen) whose poses of the same windows are a second
            target: the same three terms against them are added, times ``distill_weight``.

    Returns:
        the loss (scalar tensor) and its terms as detached scalar tensors (reading them waits for the
        device): rotation, orientation, position, distill (the teacher terms; 0 without a teacher), and
        ``mpjpe`` [m], the mean joint position error with the pelvis at the rest pelvis, as the FK loss
        sees the joints (``eval`` places the root at the head).
    """
    poses = model if isinstance(model, DistributedDataParallel) else _Poses(model)
    per_frame = getattr(poses, "module", poses).network.per_frame
    with autocast(features.device, bf16):
        root, body, pelvis = poses(features)
    if not per_frame:  # the faithful network predicts the window's last frame only
        rot6d = rot6d[:, -1]
    else:
        rest = rest[:, None]
    pred6d = torch.cat([root, body], -1).float().view(rot6d.shape)
    zero = torch.zeros(rot6d.shape[:-2] + (3,), dtype=rot6d.dtype, device=rot6d.device)
    pred_pos, _ = forward_kinematics(rot6d_to_matrix(pred6d), zero, rest)
    rotation, orientation, position, true_pos = _pose_terms(pred6d, rot6d, rest, pred_pos)
    loss = rotation + orientation_weight * orientation + position_weight * position
    if pelvis is not None:  # ablation: the pelvis position relative to the head, regressed [m]
        loss = loss + F.l1_loss(pelvis, true_pos[..., 0, :] - true_pos[..., HEAD, :])
    distill = torch.zeros((), device=loss.device)
    if teacher is not None:  # distillation: the teacher's rotations of the same frames as a second target
        with torch.no_grad(), autocast(features.device, bf16):
            teacher6d = torch.cat(teacher(features), -1).float().view(rot6d.shape)
        t_rotation, t_orientation, t_position, _ = _pose_terms(pred6d, teacher6d, rest, pred_pos)
        distill = t_rotation + orientation_weight * t_orientation + position_weight * t_position
        loss = loss + distill_weight * distill
    mpjpe = (pred_pos - true_pos).detach().norm(dim=-1).mean()
    return loss, dict(rotation=rotation.detach(), orientation=orientation.detach(), position=position.detach(),
                      distill=distill.detach(), mpjpe=mpjpe)


def learning_rate(config: TrainConfig, step: int, elapsed: float) -> float:
    """Learning rate at ``step`` after ``elapsed`` training seconds."""
    if config.schedule == "step":
        return config.lr * 0.5 ** (step // config.lr_step_iters)
    if step < config.warmup_iters:
        return config.lr * (step + 1) / config.warmup_iters
    progress = max(step / config.iters if config.iters else 0.0,
                   elapsed / (60 * config.minutes) if config.minutes else 0.0)
    return config.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


# ------------------------------------------------------------ randomness ---

_STARTS, _AUGMENT, _DROPOUT = range(3)  # the random streams of a training step


def step_seed(seed: int, step: int, stream: int, rank: int = 0) -> int:
    """The 64-bit seed of one random stream of one step on one rank (numpy SeedSequence of all four)."""
    return int(np.random.SeedSequence([seed, step, stream, rank]).generate_state(1, np.uint64)[0])


def _load_init(model: torch.nn.Module, init: str) -> None:
    """Copy the weights of checkpoint ``init`` ('default': the shipped model) into ``model``; CheckpointError
    when it is another network or size. A shallower causal network of the same width (a student) takes the
    embedding, the first blocks, the final norm and the heads of a deeper one."""
    from .checkpoint import load_checkpoint
    from .networks import model_name

    source = load_checkpoint(init).model
    same = {k: v for k, v in source.model_args.items() if k != "num_layers"} == {
        k: v for k, v in model.model_args.items() if k != "num_layers"}
    shallower = (same and isinstance(model, CausalAvatarPoser) and isinstance(source, CausalAvatarPoser)
                 and len(model.blocks) <= len(source.blocks))
    if model_name(source) != model_name(model) or not (source.model_args == model.model_args or shallower):
        raise CheckpointError(f"--init {init}: a {model_name(source)} network with {source.model_args}, but this "
                              f"run trains a {model_name(model)} network with {model.model_args}")
    state = source.state_dict()
    model.load_state_dict({k: state[k] for k in model.state_dict()})  # a student: blocks past its depth are left


def _load_teacher(teacher: str, model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """The frozen causal network of checkpoint ``teacher`` on ``device``; CheckpointError unless it is a causal
    network with ``model``'s inputs and window."""
    from .checkpoint import load_checkpoint

    network = load_checkpoint(teacher).model
    if not (isinstance(network, CausalAvatarPoser) and network.num_inputs == model.num_inputs
            and network.window == model.window and network.pelvis_decoder is None):
        raise CheckpointError(f"--teacher {teacher}: needs a causal network with {model.num_inputs} inputs and "
                              f"window {model.window}, got {network.model_args}")
    return network.to(device).eval().requires_grad_(False)


def window_starts(data: MotionWindows, config: TrainConfig, step: int, rank: int = 0, world: int = 1
                  ) -> torch.Tensor:
    """Rows (batch_size,) where rank ``rank``'s windows of ``step`` start, out of ``world`` ranks.

    A DistributedSampler gives each rank a disjoint share of one shuffled list of a data set's
    indices. Windows are drawn with replacement, so the equivalent here is one draw of
    ``batch_size x world`` starts per step, the same on every rank (seeded by seed and step),
    cut into ``world`` disjoint slices: rank r trains on slice r. Together the ranks train on the
    windows that one process with a batch of ``batch_size x world`` draws.
    """
    b = config.batch_size
    generator = torch.Generator().manual_seed(step_seed(config.seed, step, _STARTS))
    index = torch.randint(len(data.starts), (world * b,), generator=generator)
    return data.starts[index[rank * b:(rank + 1) * b]]


# ------------------------------------------------------------------ loop ---

def _write_log(path: Path, rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, LOG_COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    write_text(path, buffer.getvalue())


def _read_log(path: Path, up_to_step: int) -> list[dict]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [row for row in csv.DictReader(f) if int(row["step"]) <= up_to_step]


def _join_processes(device_name: str) -> tuple[int, int, torch.device]:
    """This process's rank, the number of processes and this process's device.

    Under torchrun (WORLD_SIZE > 1; it also sets RANK, LOCAL_RANK and the rendezvous address)
    the process joins the process group: a CUDA rank takes the GPU cuda:LOCAL_RANK and talks
    over NCCL, a CPU rank over gloo.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and device_name in ("auto", "cuda") and torch.cuda.is_available():
        torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))  # before any CUDA tensor: 'cuda' is then this GPU
    device = resolve_device(device_name)
    if world == 1:
        return 0, 1, device
    if device.type not in ("cuda", "cpu"):
        raise AvatarPoserError(f"several processes train on CUDA GPUs (nccl) or on CPUs (gloo), not on {device.type}")
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), world, device


def _on_cpu(value):
    """``value`` (tensors in nested dicts and lists) with every tensor on the CPU: a checkpoint that loads anywhere."""
    if isinstance(value, torch.Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return {k: _on_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_on_cpu(v) for v in value)
    return value


def _check_replicas(model: nn.Module, step: int) -> None:
    """RuntimeError unless every rank holds the same weights (DDP keeps them equal; rank 0 saves its own)."""
    flat = torch.cat([p.detach().flatten() for p in model.parameters()]).float()
    ours = torch.stack([flat.sum(), flat.square().sum()])
    spread = torch.cat([ours, -ours])
    dist.all_reduce(spread, op=dist.ReduceOp.MAX)  # the largest and minus the smallest over the ranks
    if not torch.equal(spread[:2], -spread[2:]):
        raise RuntimeError(f"step {step}: the processes' weights differ (sums from {-spread[2].item()} to "
                           f"{spread[0].item()}); DistributedDataParallel should keep them equal")


def train(config: TrainConfig, resume: bool = False) -> Path:
    """Run (or continue) training; returns the checkpoint path. Under torchrun every process runs this."""
    from tqdm import tqdm

    torch.set_num_threads(config.threads)
    rank, world, device = _join_processes(config.device)
    master = rank == 0  # writes the checkpoint and the logs
    out = Path(config.out)
    ckpt_path, log_path = out / CHECKPOINT_FILE, out / "log.csv"
    torch.manual_seed(config.seed)  # the same initial weights on every rank
    ablated = {k: v for k, v in (("stabilizer", config.stabilizer), ("regress_pelvis", config.regress_pelvis))
               if v != TrainConfig.__dataclass_fields__[k].default}
    model = build_model(config.model, config.inputs, **ablated, **({"num_layers": config.layers} if config.layers else {}))
    teacher = _load_teacher(config.teacher, model, device) if config.teacher else None
    data = MotionWindows(config.data, config.train_split, config.inputs, config.window,  # every process: the
                         Augmentation() if config.augment else NO_AUGMENTATION)             # whole set, CPU
    val = None
    if master and config.val_windows and (Path(config.data) / f"{config.val_split}.txt").is_file():
        val_data = MotionWindows(config.data, config.val_split, config.inputs, config.window)
        val = [x.to(device) for x in val_data.sample(config.val_windows, torch.Generator().manual_seed(config.seed + 2))]
    step, elapsed = 0, 0.0
    if resume:
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        model.load_state_dict(ckpt["model"])
        step, elapsed = ckpt["step"], ckpt["elapsed_s"]
    elif isinstance(model, CausalAvatarPoser):
        stats = torch.Generator().manual_seed(config.seed + 3)
        draws, size = NORMALIZATION_BATCHES
        canonical = torch.cat([canonicalize_features(data.sample(size, stats)[0]).flatten(0, 1) for _ in range(draws)])
        model.set_normalization(canonical.mean(0), canonical.std(0))
    if config.init and not resume:  # a warm start: the weights (normalisation included) of another run
        _load_init(model, config.init)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    if resume:
        optimizer.load_state_dict(ckpt["optimizer"])
    if world > 1:  # gradients averaged over the processes in backward()
        net = DistributedDataParallel(_Poses(model), device_ids=[device.index] if device.type == "cuda" else None)
    else:
        net = model
    rows, board, training_head_height = [], None, None
    if master:
        from torch.utils.tensorboard import SummaryWriter

        rows = _read_log(log_path, step) if resume else []
        board = SummaryWriter(str(out), purge_step=step if resume else None)  # a resumed run replaces later events
        training_head_height = measure_standing_head_height(Motion.load(Path(config.data) / name) for name in
                                                            data.names[:: max(1, len(data.names) // 400)])
        print(f"{config.model}: {sum(p.numel() for p in model.parameters()):,} parameters; "
              f"{data.num_frames:,} frames in {data.num_clips} of {data.num_listed} train clips; "
              f"augmentation {'on' if config.augment else 'off'}; {world} process{'es' if world > 1 else ''} "
              f"on {device.type}, {world * config.batch_size} windows per step")

    def save() -> None:
        ckpt = {**checkpoint_state(model), "config": dataclasses.asdict(config), "step": step, "elapsed_s": elapsed,
                "world_size": world,
                "training_rest_joints": data.rest.median(0).values.double(),  # the training body (calibration template)
                "training_head_height": training_head_height, "optimizer": optimizer.state_dict()}
        with atomic_path(ckpt_path) as tmp:
            torch.save(_on_cpu(ckpt), tmp)

    def validate() -> tuple[float, float]:
        """Mean loss and MPJPE [cm] (``pose_loss``'s) of the validation windows; nan without a test split."""
        if val is None:
            return math.nan, math.nan
        model.eval()
        loss = mpjpe = 0.0
        with torch.no_grad():
            for i in range(0, len(val[0]), 64):
                part = [x[i:i + 64] for x in val]
                value, terms = pose_loss(model, *part, config.orientation_weight, config.bf16, config.position_weight)
                loss, mpjpe = loss + value.item() * len(part[0]), mpjpe + terms["mpjpe"].item() * len(part[0])
        model.train()
        return loss / len(val[0]), METRES_TO_CM * mpjpe / len(val[0])

    def done() -> bool:
        return (config.iters and step >= config.iters) or (config.minutes and elapsed >= 60 * config.minutes)

    bar = tqdm(total=config.iters or None, initial=step, unit="step", dynamic_ncols=True, disable=not master)
    model.train()
    last_save, start = elapsed, time.monotonic() - elapsed
    while not done():
        lr = learning_rate(config, step, elapsed)
        for group in optimizer.param_groups:
            group["lr"] = lr
        torch.manual_seed(step_seed(config.seed, step, _DROPOUT, rank))  # the faithful model's dropout
        batch = data.windows(window_starts(data, config, step, rank, world),
                             torch.Generator().manual_seed(step_seed(config.seed, step, _AUGMENT, rank)))
        loss, terms = pose_loss(net, *(x.to(device) for x in batch), config.orientation_weight, config.bf16,
                                config.position_weight, teacher, config.distill_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        step += 1
        bar.update(1)
        if step % config.log_every and step != config.iters:
            continue  # the device runs ahead: nothing is read back between log steps
        # Every log_every steps: the time (the slowest process's) decides the budget and checkpoints on
        # every process alike; the loss terms are averaged over the processes.
        values, elapsed = torch.stack([loss.detach(), *(terms[k] for k in LOSS_TERMS)]), time.monotonic() - start
        if world > 1:
            clock = torch.tensor([elapsed], dtype=torch.float64, device=device)
            dist.all_reduce(clock, op=dist.ReduceOp.MAX)
            dist.all_reduce(values)
            elapsed, values = clock.item(), values / world
        checkpoint = done() or elapsed - last_save >= 60 * config.checkpoint_minutes
        if checkpoint and world > 1:
            _check_replicas(model, step)
        if master:
            loss_value, *term_values = values.tolist()
            val_loss, val_mpjpe = validate() if checkpoint else (math.nan, math.nan)
            rows.append(dict(step=step, loss=f"{loss_value:.5f}", **{k: f"{v:.5f}" for k, v in zip(LOSS_TERMS, term_values)},
                             val_loss=f"{val_loss:.5f}", val_mpjpe_cm=f"{val_mpjpe:.3f}", lr=f"{lr:.3g}",
                             elapsed_s=f"{elapsed:.1f}"))
            _write_log(log_path, rows)
            for name, value in (("loss", loss_value), *zip(LOSS_TERMS, term_values), ("lr", lr)):
                board.add_scalar(f"train/{name}", value, step)
            if checkpoint and val is not None:
                board.add_scalar("val/loss", val_loss, step)
                board.add_scalar("val/mpjpe_cm", val_mpjpe, step)
            bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{lr:.2g}")
        if checkpoint:
            if master:
                save()
                board.flush()
            last_save = elapsed
    bar.close()
    if master:
        board.close()
    if world > 1:
        dist.barrier()  # leave together: a rank that tore gloo down while rank 0 still saved aborted at exit (-6)
        dist.destroy_process_group()
    return ckpt_path
