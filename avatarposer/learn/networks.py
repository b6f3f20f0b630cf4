"""The pose networks: tracker features (``headset.features``; (B,T,18K), K = 3 or 4 trackers) -> 6D rotations
(root = global orientation, then the 21 body joints).

* :class:`AvatarPoser` -- the ECCV 2022 network, layer for layer and named as
  the official code names it, so an official ``avatarposer.pth`` loads
  (``avatarposer convert-official``, :func:`avatarposer.learn.checkpoint.load_official_state_dict`). A 40-frame
  window goes through a non-causal post-norm transformer encoder; the last token gives the pose of the
  window's last frame.
* :class:`CausalAvatarPoser` -- the project's default. Causal self-attention over
  the last ``window`` frames with a learned relative-position bias, trained on
  every frame of a sequence, so streaming reuses cached keys and values
  (:class:`KVCache`, ``runtime/streaming.py``). Each frame's trackers are expressed in
  that frame's head heading frame (horizontal head position and yaw removed), so
  the model is invariant to where the user stands and faces; the root
  orientation is rotated back into the world.

:func:`build_model` builds either within the size caps; checkpoints are ``learn/checkpoint.py``, running them
causally ``learn/predictor.py``.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ..errors import AvatarPoserError
from ..geometry.heading import heading_cos_sin
from ..geometry.rotations import matrix_to_rot6d, rot6d_to_matrix
from ..geometry.skeleton import HEAD, NUM_JOINTS
from ..headset.features import FEATURE_DIM, feature_slices, num_inputs_of, tracker_features

WINDOW = 40  # frames of context, AvatarPoser's window at 60 fps
MODEL_NAMES = ("avatarposer", "default")

# Caps on the network sizes :func:`build_model` builds (checked before anything is allocated, so a checkpoint's
# ``model_args`` cannot ask for gigabytes). The shipped networks: width 256, 3 layers, 8 heads, ff 1024/2048,
# window 40, 2.4-3.9 M parameters.
MODEL_ARG_RANGES = {"embed_dim": (1, 2048), "num_layers": (1, 32), "num_heads": (1, 64), "ff_dim": (1, 16384),
                    "window": (1, 2048)}
MAX_PARAMETERS = 50_000_000  # transformer weights, estimated from the sizes: 200 MB as float32


# ------------------------------------------------------------- networks ---

class AvatarPoser(nn.Module):
    """The original AvatarPoser network (Jiang et al., ECCV 2022).

    Linear embedding, 3 post-norm transformer encoder layers (PyTorch defaults:
    feed-forward 2048, dropout 0.1, ReLU; sequence-first as the official code
    permutes to (T,B,C)), no positional encoding; the last token feeds two MLP
    heads. Parameter names match the official ``models/network.py``.
    """

    per_frame = False  # predicts the last frame of each window only

    def __init__(self, num_inputs: int = 3, embed_dim: int = 256, num_layers: int = 3, num_heads: int = 8,
                 ff_dim: int = 2048, dropout: float = 0.1):
        super().__init__()
        self.model_args = dict(num_inputs=num_inputs, embed_dim=embed_dim, num_layers=num_layers,
                               num_heads=num_heads, ff_dim=ff_dim, dropout=dropout)
        self.num_inputs = num_inputs
        self.window = WINDOW
        self.linear_embedding = nn.Linear(FEATURE_DIM[num_inputs], embed_dim)
        layer = nn.TransformerEncoderLayer(embed_dim, num_heads, ff_dim, dropout)
        self.transformer_encoder = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        self.stabilizer = nn.Sequential(nn.Linear(embed_dim, 256), nn.ReLU(), nn.Linear(256, 6))
        self.joint_rotation_decoder = nn.Sequential(nn.Linear(embed_dim, 256), nn.ReLU(), nn.Linear(256, 126))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,T,18K) window of features -> root 6D (B,6) and body 6D (B,126) of the last frame."""
        x = self.linear_embedding(features).permute(1, 0, 2)
        x = self.transformer_encoder(x).permute(1, 0, 2)[:, -1]
        return self.stabilizer(x), self.joint_rotation_decoder(x)


class KVCache:
    """Keys and values of the last ``window - 1`` frames for each attention layer.

    Shared by chunked prediction and streaming: ``CausalAvatarPoser.forward``
    appends the new frames' keys/values and keeps the most recent ones.
    """

    def __init__(self, num_layers: int, window: int):
        self.window = window
        self.keys: list[torch.Tensor | None] = [None] * num_layers
        self.values: list[torch.Tensor | None] = [None] * num_layers

    @property
    def length(self) -> int:
        """Number of past frames held (0 .. window-1)."""
        return 0 if self.keys[0] is None else self.keys[0].shape[-2]

    def extend(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Past + new keys and values (B,H,P+C,Dh) for ``layer``; remembers the last window-1."""
        if self.keys[layer] is not None:
            k = torch.cat([self.keys[layer], k], -2)
            v = torch.cat([self.values[layer], v], -2)
        self.keys[layer], self.values[layer] = k[..., -(self.window - 1):, :], v[..., -(self.window - 1):, :]
        return k, v


class _StepCache:
    """Fixed-shape keys and values of one stream, one tensor per layer, for the exported step graph.

    Each layer's keys and values are (1, heads, window-1, head_dim): the last
    ``window - 1`` frames, **newest last**; only the last ``length`` slots hold
    frames (the attention masks the others). :meth:`extend` has
    :class:`KVCache`'s contract for one new frame, so the network code is
    shared; the next frame's cache is ``next_keys`` / ``next_values``.
    """

    def __init__(self, keys: list[torch.Tensor], values: list[torch.Tensor]):
        self.past_keys, self.past_values = list(keys), list(values)
        self.next_keys: list[torch.Tensor | None] = [None] * len(keys)
        self.next_values: list[torch.Tensor | None] = [None] * len(keys)

    def extend(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Past + new keys and values (1,H,window,Dh) for ``layer`` from the new frame's (1,H,1,Dh)."""
        k = torch.cat([self.past_keys[layer], k], -2)
        v = torch.cat([self.past_values[layer], v], -2)
        self.next_keys[layer], self.next_values[layer] = k[:, :, 1:], v[:, :, 1:]
        return k, v


class _CausalBlock(nn.Module):
    """Pre-norm transformer block: causal multi-head self-attention and a GELU MLP."""

    def __init__(self, embed_dim: int, num_heads: int, ff_dim: int):
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(embed_dim)
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.proj = nn.Linear(embed_dim, embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(nn.Linear(embed_dim, ff_dim), nn.GELU(), nn.Linear(ff_dim, embed_dim))

    def forward(self, x: torch.Tensor, attn_bias: torch.Tensor, cache: KVCache | _StepCache | None, layer: int
                ) -> torch.Tensor:
        b, c, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, c, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        if cache is not None:
            k, v = cache.extend(layer, k, v)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_bias)
        x = x + self.proj(y.transpose(1, 2).reshape(b, c, d))
        return x + self.mlp(self.norm2(x))


def head_heading(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Heading of the head tracker (tracker 0) in each feature row.

    The heading is :mod:`avatarposer.geometry.heading`'s: the head's forward axis (body +z)
    levelled about its left-right axis, defined when the user looks straight up or down.

    Args:
        features: (...,18K) tracker features.

    Returns:
        cos and sin (...) of the heading's angle from world +x about +z, and
        origin (...,3) the head's horizontal position [m] (z = 0).
    """
    layout = feature_slices(num_inputs_of(features.shape[-1]))
    cos, sin = heading_cos_sin(rot6d_to_matrix(features[..., layout.tracker_rotation(0)]))
    origin = features[..., layout.tracker_position(0)] * torch.tensor([1.0, 1.0, 0.0], dtype=features.dtype,
                                                                      device=features.device)
    return cos, sin, origin


def rotate_about_z(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """(...,N,3) vectors rotated by the angle with (...) ``cos``, ``sin`` about world z (elementwise, fp32-safe)."""
    # Elementwise as [c x - s y, s x + c y, z] (the same floats), in few ops so the exported step graph stays small.
    c, s = cos[..., None, None], sin[..., None, None]
    return (v * torch.cat([c, c, torch.ones_like(c)], -1)
            + v[..., [1, 0, 2]] * torch.cat([-s, s, torch.zeros_like(s)], -1))


def canonicalize_features(features: torch.Tensor) -> torch.Tensor:
    """(...,18K) features -> the same features in each row's own head heading frame.

    Rotations, positions and position deltas are rotated by minus the heading
    of :func:`head_heading`; positions are taken relative to the head's
    horizontal position. Rotation velocities are frame-invariant and kept.
    """
    layout = feature_slices(num_inputs_of(features.shape[-1]))
    k = layout.num_inputs
    cos, sin, origin = head_heading(features)
    lead = features.shape[:-1]
    rot = rotate_about_z(features[..., layout.rotation].reshape(*lead, 2 * k, 3), cos, -sin)
    pos = rotate_about_z(features[..., layout.position].reshape(*lead, k, 3) - origin[..., None, :], cos, -sin)
    delta = rotate_about_z(features[..., layout.position_delta].reshape(*lead, k, 3), cos, -sin)
    return torch.cat([rot.reshape(*lead, -1), features[..., layout.rotation_velocity],
                      pos.reshape(*lead, -1), delta.reshape(*lead, -1)], -1)


class CausalAvatarPoser(nn.Module):
    """Causal, translation- and yaw-invariant AvatarPoser (the project's default model).

    Same width and depth as :class:`AvatarPoser` (256, 3 layers, 8 heads) with a
    narrower feed-forward (1024). Every frame attends to itself and the previous
    ``window - 1`` frames, with a learned per-head bias for each frame offset
    (initialised to ALiBi's recency slopes). Features are canonicalised per
    frame (:func:`canonicalize_features`) and standardised with the training
    set's mean and std (buffers set by ``train.py``).
    """

    per_frame = True  # predicts every frame

    def __init__(self, num_inputs: int = 3, embed_dim: int = 256, num_layers: int = 3, num_heads: int = 8,
                 ff_dim: int = 1024, window: int = WINDOW, stabilizer: bool = True, regress_pelvis: bool = False):
        super().__init__()
        self.model_args = dict(num_inputs=num_inputs, embed_dim=embed_dim, num_layers=num_layers,
                               num_heads=num_heads, ff_dim=ff_dim, window=window, stabilizer=stabilizer,
                               regress_pelvis=regress_pelvis)
        self.num_inputs = num_inputs
        self.window = window
        dim = FEATURE_DIM[num_inputs]
        self.register_buffer("feature_mean", torch.zeros(dim))
        self.register_buffer("feature_std", torch.ones(dim))
        self.linear_embedding = nn.Linear(dim, embed_dim)
        slopes = 2.0 ** (-8.0 * torch.arange(1, num_heads + 1) / num_heads)
        self.relative_bias = nn.Parameter(-slopes[:, None] * torch.arange(window, dtype=torch.float32))
        self.blocks = nn.ModuleList(_CausalBlock(embed_dim, num_heads, ff_dim) for _ in range(num_layers))
        self.final_norm = nn.LayerNorm(embed_dim)
        # Ablation "no Stabilizer" (stabilizer=False): the global orientation follows from the
        # tracked head rotation through the predicted spine-neck-head chain (root_from_head).
        self.stabilizer = (nn.Sequential(nn.Linear(embed_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 6))
                           if stabilizer else None)
        self.joint_rotation_decoder = nn.Sequential(nn.Linear(embed_dim, embed_dim), nn.ReLU(),
                                                    nn.Linear(embed_dim, 126))
        # Ablation "regress the pelvis" (regress_pelvis=True): the pelvis position relative to the
        # head [m], in the head heading frame, replaces root placement through the kinematic chain.
        self.pelvis_decoder = (nn.Sequential(nn.Linear(embed_dim, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 3))
                               if regress_pelvis else None)

    def new_cache(self) -> KVCache:
        """An empty :class:`KVCache` for streaming or chunked prediction."""
        return KVCache(len(self.blocks), self.window)

    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Store (18K,) mean and std of canonicalised training features."""
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(std.clamp(min=1e-3))

    def attention_bias(self, past: int, chunk: int) -> torch.Tensor:
        """(H, chunk, past+chunk) additive attention bias: learned offset bias, -inf outside the window."""
        device = self.relative_bias.device
        offset = (past + torch.arange(chunk, device=device))[:, None] - torch.arange(past + chunk, device=device)[None, :]
        inside = (offset >= 0) & (offset < self.window)
        bias = self.relative_bias[:, offset.clamp(0, self.window - 1)]
        return bias.masked_fill(~inside, float("-inf"))

    def forward(self, features: torch.Tensor, cache: KVCache | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-frame root 6D (B,T,6) and body 6D (B,T,126); see :meth:`forward_with_pelvis`."""
        return self.forward_with_pelvis(features, cache)[:2]

    def forward_with_pelvis(self, features: torch.Tensor, cache: KVCache | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Per-frame poses of a sequence (or the next chunk of a stream).

        Args:
            features: (B,T,18K) tracker features, frames in time order.
            cache: keys/values of earlier frames of the same stream; extended in place.

        Returns:
            root 6D (B,T,6) in the world frame, body 6D (B,T,126), one per frame, and the
            pelvis position relative to the head (B,T,3) [m] in the world frame (None
            unless ``regress_pelvis``).
        """
        bias = self.attention_bias(0 if cache is None else cache.length, features.shape[1])
        return self._forward(features, bias, cache)

    def step(self, rotations: torch.Tensor, positions: torch.Tensor, past_length: torch.Tensor,
             past_keys: list[torch.Tensor], past_values: list[torch.Tensor]
             ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """One streaming frame with a fixed-shape cache: the graph that ``onnx_step.py`` exports.

        Args:
            rotations: (2,K,3,3) global tracker rotations of the previous and this frame.
            positions: (2,K,3) [m] world tracker positions of the previous and this frame.
            past_length: (1,) int64, frames held in the cache (0 .. window-1).
            past_keys, past_values: per layer (1, heads, window-1, head_dim), earlier frames newest
                last; only the last ``past_length`` slots are read. Zeros and 0 start a stream.

        Returns:
            local rotations (22,3,3) of this frame (root = global orientation, world frame), the
            next length (1,) int64 ``min(past_length + 1, window - 1)``, and the next keys and
            values per layer (the inputs shifted by one frame, this frame's last).
        """
        if self.pelvis_decoder is not None:
            raise AvatarPoserError("the step graph does not support the pelvis-regression ablation")
        features = tracker_features(rotations[None], positions[None])  # (1,1,18K)
        past = self.window - 1
        bias = self.attention_bias(past, 1)  # (H,1,window): the key in slot j is past - j frames old
        empty = torch.arange(past + 1, device=past_length.device) < past - past_length  # slots not yet filled
        cache = _StepCache(past_keys, past_values)
        root, body, _ = self._forward(features, bias.masked_fill(empty, float("-inf")), cache)
        return (pose_from_6d(root, body)[0, 0], torch.clamp(past_length + 1, max=past),
                cache.next_keys, cache.next_values)

    def _forward(self, features: torch.Tensor, bias: torch.Tensor, cache: KVCache | _StepCache | None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """:meth:`forward_with_pelvis` with the attention bias (H,T,P+T) given."""
        cos, sin, _ = head_heading(features)
        x = (canonicalize_features(features) - self.feature_mean) / self.feature_std
        x = self.linear_embedding(x)
        bias = bias.to(x.dtype)
        for layer, block in enumerate(self.blocks):
            x = block(x, bias, cache, layer)
        x = self.final_norm(x)
        body = self.joint_rotation_decoder(x).float()
        pelvis = None
        if self.pelvis_decoder is not None:
            pelvis = rotate_about_z(self.pelvis_decoder(x).float()[..., None, :], cos, sin)[..., 0, :]
        if self.stabilizer is None:
            head6d = features[..., feature_slices(self.num_inputs).tracker_rotation(0)]
            return root_from_head(head6d.float(), body), body, pelvis
        root = self.stabilizer(x).float()
        root = rotate_about_z(root.view(*root.shape[:-1], 2, 3), cos, sin).flatten(-2)  # back to the world
        return root, body, pelvis


HEAD_CHAIN = (3, 6, 9, 12, HEAD)  # spine1, spine2, spine3, neck, head: pelvis -> head


def root_from_head(head6d: torch.Tensor, body6d: torch.Tensor) -> torch.Tensor:
    """Global orientation 6D (...,6) that puts the head at its tracked rotation.

    ``R_root = R_head (L_spine1 L_spine2 L_spine3 L_neck L_head)^T`` with the
    tracked head rotation ``head6d`` (...,6) (world) and the predicted local
    rotations in ``body6d`` (...,126) (SMPL joints 1-21).
    """
    local = rot6d_to_matrix(body6d.view(*body6d.shape[:-1], NUM_JOINTS - 1, 6))
    chain = local[..., HEAD_CHAIN[0] - 1, :, :]
    for j in HEAD_CHAIN[1:]:
        chain = chain @ local[..., j - 1, :, :]
    return matrix_to_rot6d(rot6d_to_matrix(head6d) @ chain.transpose(-1, -2))


# Ablation arguments of CausalAvatarPoser and the value the faithful AvatarPoser has built in.
_FAITHFUL_ABLATION_ARGS = {"stabilizer": True, "regress_pelvis": False}


def _short(value, limit: int = 40) -> str:
    """A repr of ``value`` of at most ``limit`` characters, for messages."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_model_args(name, num_inputs, model_args: dict) -> None:
    """Raise ValueError unless ``name``, ``num_inputs`` and ``model_args`` describe a network :func:`build_model`
    can build within ``MODEL_ARG_RANGES`` and ``MAX_PARAMETERS``."""
    if name not in MODEL_NAMES:
        raise AvatarPoserError(f"unknown model {_short(name)}; choose one of {', '.join(MODEL_NAMES)}")
    if type(num_inputs) is not int or num_inputs not in FEATURE_DIM:
        raise AvatarPoserError(f"num_inputs must be one of {sorted(FEATURE_DIM)}, got {_short(num_inputs)}")
    known = {"embed_dim", "num_layers", "num_heads", "ff_dim"} | (
        {"window", "stabilizer", "regress_pelvis"} if name == "default" else {"dropout", *_FAITHFUL_ABLATION_ARGS})
    unknown = [str(k)[:40] for k in model_args if k not in known]
    if unknown:
        raise AvatarPoserError(f"the {name!r} model has no argument(s) {unknown[:5]}; it takes "
                               f"{', '.join(sorted(known))}")
    for key, (low, high) in MODEL_ARG_RANGES.items():
        value = model_args.get(key)
        if key in model_args and not (type(value) is int and low <= value <= high):
            raise AvatarPoserError(f"{key} must be an integer in [{low}, {high}], got {_short(value)}")
    for key in ("stabilizer", "regress_pelvis"):
        if key in model_args and type(model_args[key]) is not bool:
            raise AvatarPoserError(f"{key} must be true or false, got {_short(model_args[key])}")
    dropout = model_args.get("dropout", 0.0)
    if type(dropout) not in (int, float) or not 0.0 <= dropout < 1.0:
        raise AvatarPoserError(f"dropout must be a number in [0, 1), got {_short(dropout)}")
    width, heads = model_args.get("embed_dim", 256), model_args.get("num_heads", 8)
    if width % heads:
        raise AvatarPoserError(f"embed_dim {width} must be a multiple of num_heads {heads}")
    ff = model_args.get("ff_dim", 1024 if name == "default" else 2048)
    parameters = model_args.get("num_layers", 3) * (4 * width * width + 2 * width * ff) + 3 * width * width
    if parameters > MAX_PARAMETERS:
        raise AvatarPoserError(f"a network of width {width}, {model_args.get('num_layers', 3)} layers and feed-forward "
                               f"{ff} has about {parameters:.3g} parameters, over the {MAX_PARAMETERS:.3g} cap")


def build_model(name: str = "default", num_inputs: int = 3, **model_args) -> nn.Module:
    """A freshly initialised network: ``'avatarposer'`` (faithful) or ``'default'`` (causal).

    The ablations ``stabilizer=False`` and ``regress_pelvis=True`` exist for the default model only;
    asking the faithful one for them raises ValueError. Sizes beyond ``MODEL_ARG_RANGES`` or
    ``MAX_PARAMETERS`` raise ValueError before anything is built (:func:`check_model_args`).
    """
    check_model_args(name, num_inputs, model_args)
    if name == "avatarposer":
        for key, faithful in _FAITHFUL_ABLATION_ARGS.items():
            if key in model_args and model_args.pop(key) != faithful:
                raise AvatarPoserError(f"the 'avatarposer' model has no ablation {key}={not faithful}; "
                                       "the no-stabilizer and regress-pelvis ablations need the 'default' model")
        return AvatarPoser(num_inputs, **model_args)
    if name == "default":
        return CausalAvatarPoser(num_inputs, **model_args)
    raise AvatarPoserError(f"unknown model {name!r}; choose one of {', '.join(MODEL_NAMES)}")


def model_name(model: nn.Module) -> str:
    """``'avatarposer'`` or ``'default'`` for a network built by :func:`build_model`."""
    return "default" if isinstance(model, CausalAvatarPoser) else "avatarposer"


def pose_from_6d(root6d: torch.Tensor, body6d: torch.Tensor) -> torch.Tensor:
    """Root (...,6) and body (...,126) 6D -> (...,22,3,3) local rotations (root = global orientation)."""
    return rot6d_to_matrix(torch.cat([root6d, body6d], -1).view(*root6d.shape[:-1], NUM_JOINTS, 6))


