"""The streaming network as an ONNX step graph, run by onnxruntime on one thread.

:meth:`~avatarposer.learn.networks.CausalAvatarPoser.step` -- one frame of tracker poses
in, that frame's 22 local rotations out, with the keys and values of the last
``window - 1`` frames carried as fixed-shape inputs and outputs -- is exported
with ``torch.onnx.export``, so the graph *is* the torch model: feature
construction (``features.tracker_features`` on the two-frame window), the head
heading frame and normalisation, the causal blocks, the heads, the root back in
the world, and 6D -> matrix. :class:`OnnxStep` runs it frame after frame;
:func:`export_step_onnx` writes it for engines (Unity Sentis, C++ onnxruntime).
The inputs, outputs and cache semantics are documented in ``docs/onnx.md`` and
in the graph's ``metadata_props``.

``quantize='int8'`` stores the weights of the transformer blocks' matrix
products as int8 (``onnxruntime.quantization.quantize_dynamic``, one scale per
output channel, activations quantised on the fly); the embedding and the output
heads stay fp32. At batch 1 the network is memory-bound, so this is about
twice as fast; rotation-matrix entries move by about 1e-2 and the held-out
MPJPE by about 1e-3 cm (measured in ``docs/onnx.md``).
"""
from __future__ import annotations

import collections
import hashlib
import io
import json
import tempfile
import threading
import warnings
import weakref
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_path
from ..errors import AvatarPoserError
from .networks import CausalAvatarPoser

FORMAT = "avatarposer-step-v1"  # metadata "format": bump when the inputs or outputs change
OPSET = 17  # LayerNormalization is an operator from opset 17 on; older engines (Sentis < 2.6) need 15
OPSETS = (15, 16, 17)
QUANTIZE = ("none", "int8")


def input_names(num_layers: int) -> list[str]:
    """Graph input names: rotations, positions, past_length, past_key_<i>..., past_value_<i>..."""
    return (["rotations", "positions", "past_length"] + [f"past_key_{i}" for i in range(num_layers)]
            + [f"past_value_{i}" for i in range(num_layers)])


def output_names(num_layers: int) -> list[str]:
    """Graph output names: local_rotations, length, key_<i>..., value_<i>... (fed back as the past_* inputs)."""
    return (["local_rotations", "length"] + [f"key_{i}" for i in range(num_layers)]
            + [f"value_{i}" for i in range(num_layers)])


class OnnxStepError(AvatarPoserError):
    """A step graph that cannot be used (foreign file, other model, bad option); the message names it."""


def _quantize_name(quantize: bool | str) -> str:
    """``'none'`` or ``'int8'`` from ``quantize`` (False/True or either name)."""
    name = ("int8" if quantize else "none") if isinstance(quantize, bool) else quantize
    if name not in QUANTIZE:
        raise OnnxStepError(f"quantize must be one of {', '.join(QUANTIZE)} (or False/True), got {quantize!r}")
    return name


def _check_model(model) -> CausalAvatarPoser:
    if not isinstance(model, CausalAvatarPoser):
        raise OnnxStepError(f"the ONNX step graph needs the causal model ('default'), got {type(model).__name__}; "
                            "the faithful AvatarPoser re-encodes its whole window every frame")
    if model.pelvis_decoder is not None:
        raise OnnxStepError("the ONNX step graph does not support the pelvis-regression ablation (regress_pelvis)")
    return model


def cache_shape(model: CausalAvatarPoser) -> tuple[int, int, int, int]:
    """(1, heads, window-1, head_dim): the shape of each layer's ``past_key_<i>`` / ``past_value_<i>``."""
    heads = model.blocks[0].num_heads
    return 1, heads, model.window - 1, model.blocks[0].qkv.in_features // heads


def model_fingerprint(model: CausalAvatarPoser) -> str:
    """SHA-256 (hex) of the model's arguments and weights: ties a step graph to the model it came from.

    Cached per model object until a weight changes (tensor version counters), so that building a
    stream for a loaded model costs no hashing.
    """
    state = model.state_dict()
    versions = tuple((name, value._version, value.data_ptr()) for name, value in state.items())
    cached = _FINGERPRINTS.get(model)
    if cached is not None and cached[0] == versions:
        return cached[1]
    digest = hashlib.sha256(json.dumps(model.model_args, sort_keys=True).encode())
    for name, value in sorted(state.items()):
        digest.update(name.encode())
        digest.update(value.detach().float().contiguous().numpy().tobytes())
    _FINGERPRINTS[model] = (versions, digest.hexdigest())
    return digest.hexdigest()


def _session(key: tuple, graph: bytes):
    """The onnxruntime session of ``graph``, shared by every :class:`OnnxStep` of the same graph.

    An ``InferenceSession`` may run from several threads at once; each step binds its own buffers.
    Building one takes 150-200 ms, which a live server must not spend per connection.
    """
    import onnxruntime as ort

    with _SESSIONS_LOCK:
        session = _SESSIONS.get(key)
        if session is None:
            session = ort.InferenceSession(graph, session_options(), providers=["CPUExecutionProvider"])
            _SESSIONS[key] = session
            while len(_SESSIONS) > _GRAPHS_KEPT:
                _SESSIONS.popitem(last=False)
        _SESSIONS.move_to_end(key)
        return session


def _metadata(model: CausalAvatarPoser, quantize: str, opset: int, fingerprint: str) -> dict[str, str]:
    shape, layers, k = list(cache_shape(model)), len(model.blocks), model.num_inputs
    past = shape[2]
    return {
        "format": FORMAT,
        "quantize": quantize,
        "opset": str(opset),
        "model_sha256": fingerprint,
        "model_args": json.dumps(model.model_args, sort_keys=True),
        "num_inputs": str(k),
        "num_layers": str(layers),
        "window": str(model.window),
        "cache_shape": json.dumps(shape),
        "trackers": "head (SMPL joint 15), left wrist (20), right wrist (21)" + (", pelvis (0)" if k == 4 else ""),
        "conventions": "world z-up, metres, right-handed; SMPL joint frames (y-up, face +z, +x = body's left); "
                       "rotation matrices act on column vectors; 60 frames per second",
        "inputs": json.dumps({
            "rotations": f"float32 (2,{k},3,3): global tracker rotations, previous frame then this frame",
            "positions": f"float32 (2,{k},3): world tracker positions [m], previous frame then this frame",
            "past_length": f"int64 (1,): frames held in the cache, 0..{past}; 0 (and zero caches) starts a stream",
            "past_key_<i>": f"float32 {shape}, i < {layers}: layer i's keys of earlier frames, newest last",
            "past_value_<i>": f"float32 {shape}, i < {layers}: layer i's values of earlier frames, newest last",
        }),
        "outputs": json.dumps({
            "local_rotations": "float32 (22,3,3): SMPL local rotations of this frame, joint 0 = global "
                               "orientation in the world",
            "length": f"int64 (1,): min(past_length + 1, {past}); feed back as past_length",
            "key_<i>": "float32, shape of past_key_<i>: feed back as past_key_<i> next frame",
            "value_<i>": "float32, shape of past_value_<i>: feed back as past_value_<i> next frame",
        }),
    }


class _StepModule(torch.nn.Module):
    """``model.step`` as a module's forward, for ``torch.onnx.export``."""

    def __init__(self, model: CausalAvatarPoser):
        super().__init__()
        self.model = model

    def forward(self, rotations, positions, past_length, *past):
        layers = len(self.model.blocks)
        local, length, keys, values = self.model.step(rotations, positions, past_length, past[:layers], past[layers:])
        return (local, length, *keys, *values)


def _export_fp32(model: CausalAvatarPoser, opset: int = OPSET) -> bytes:
    """The fp32 step graph of ``model`` as serialised ONNX."""
    k, shape, layers = model.num_inputs, cache_shape(model), len(model.blocks)
    args = (torch.eye(3).expand(2, k, 3, 3).contiguous(), torch.zeros(2, k, 3), torch.zeros(1, dtype=torch.int64),
            *(torch.zeros(shape) for _ in range(2 * layers)))
    buffer = io.BytesIO()
    was_training = model.training
    model.eval()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            # torch 2.13: the TorchScript exporter (dynamo=False) needs no onnxscript; it warns that it is deprecated.
            warnings.simplefilter("ignore")
            torch.onnx.export(_StepModule(model), args, buffer, dynamo=False, opset_version=opset,
                              input_names=input_names(layers), output_names=output_names(layers),
                              do_constant_folding=True)
    finally:
        model.train(was_training)
    return buffer.getvalue()


def _quantize_int8(graph: bytes) -> bytes:
    """int8 weights for the transformer blocks' matrix products (per output channel, dynamic activations).

    The embedding and the two output heads stay fp32: they hold a tenth of the weights but most
    of the quantisation error of the pose (measured in ``docs/onnx.md``).
    """
    import logging

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    proto = onnx.load_from_string(graph)
    weights = {i.name for i in proto.graph.initializer}
    nodes = [n.name for n in proto.graph.node
             if n.op_type in ("MatMul", "Gemm") and n.input[1] in weights and "/blocks." in n.name]
    if not nodes:
        raise RuntimeError("no transformer-block matrix products found to quantise (exporter naming changed?)")
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(graph)
        logger = logging.getLogger()
        level = logger.level
        logger.setLevel(logging.ERROR)  # quantize_dynamic suggests shape pre-processing; the shapes are static
        try:
            # reduce_range: 7-bit weights. On CPUs without VNNI (AVX2, AVX-512 before VNNI) onnxruntime's u8 x s8
            # products saturate with full-range weights: the pose error of a random test network was 1.5, not < 0.3.
            quantize_dynamic(src, dst, weight_type=QuantType.QInt8, per_channel=True, reduce_range=True,
                             nodes_to_quantize=nodes)
        finally:
            logger.setLevel(level)
        return dst.read_bytes()


# Serialised graphs by (model fingerprint, quantize, opset): one export per model, however many streams.
_GRAPHS: collections.OrderedDict[tuple[str, str, int], bytes] = collections.OrderedDict()
_GRAPHS_KEPT = 8
_SESSIONS: collections.OrderedDict[tuple, object] = collections.OrderedDict()  # graph key -> InferenceSession
_SESSIONS_LOCK = threading.Lock()
_GRAPHS_LOCK = threading.Lock()
_FINGERPRINTS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # model -> (weight versions, sha256)


def _build_graph(model: CausalAvatarPoser, quantize: str, opset: int, fingerprint: str) -> bytes:
    import onnx

    graph = _export_fp32(model, opset)
    if quantize == "int8":
        graph = _quantize_int8(graph)
    proto = onnx.load_from_string(graph)
    del proto.metadata_props[:]
    for key, value in _metadata(model, quantize, opset, fingerprint).items():
        proto.metadata_props.add(key=key, value=value)
    proto.producer_name, proto.doc_string = "avatarposer", "AvatarPoser streaming step graph; see metadata_props"
    return proto.SerializeToString()


def step_graph(model: CausalAvatarPoser, quantize: bool | str = "int8", opset: int = OPSET) -> bytes:
    """The serialised ONNX step graph of ``model`` (cached per weights, quantisation and opset)."""
    model = _check_model(model)
    if opset not in OPSETS:
        raise OnnxStepError(f"opset must be one of {', '.join(map(str, OPSETS))}, got {opset!r}")
    key = (model_fingerprint(model), _quantize_name(quantize), opset)
    with _GRAPHS_LOCK:  # streams built in a thread pool: one export per model
        if key not in _GRAPHS:
            _GRAPHS[key] = _build_graph(model, key[1], opset, key[0])
            while len(_GRAPHS) > _GRAPHS_KEPT:
                _GRAPHS.popitem(last=False)
        _GRAPHS.move_to_end(key)
        return _GRAPHS[key]


def export_step_onnx(model: CausalAvatarPoser, path: str | Path, quantize: bool | str = "int8",
                     opset: int = OPSET) -> Path:
    """Write the step graph of ``model`` to ``path`` (.onnx) atomically; returns the path.

    ``quantize``: ``'int8'`` (int8 block weights, for onnxruntime) or ``'none'`` (fp32, for
    engines without integer matrix products); ``opset``: the ONNX opset (15 for older engines).
    """
    path = Path(path)
    graph = step_graph(model, quantize, opset)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(graph)
    return path


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``metadata_props`` of a step graph file; :class:`OnnxStepError` for other files."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such ONNX file")
    try:
        proto = onnx.load(path, load_external_data=False)
    except Exception as exc:  # protobuf decode errors of a foreign or truncated file
        raise OnnxStepError(f"{path}: cannot read as an ONNX model ({exc})") from None
    meta = {p.key: p.value for p in proto.metadata_props}
    if meta.get("format") != FORMAT:
        raise OnnxStepError(f"{path}: not an avatarposer step graph (metadata format {meta.get('format')!r}, "
                            f"expected {FORMAT!r}); write one with `avatarposer export-onnx`")
    return meta


def session_options():
    """onnxruntime options for batch-1 streaming: one thread, sequential, all graph optimisations."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # errors only
    return options


class OnnxStep:
    """One-frame forward pass of a :class:`~avatarposer.learn.networks.CausalAvatarPoser`, run by onnxruntime.

    Holds the keys and values of the last ``window - 1`` frames; call it once
    per frame, in order (the drop-in for streaming's former numpy step).

    Args:
        model: the causal network (``Predictor.model``).
        quantize: ``'int8'`` (default, int8 weights) or ``'none'`` (fp32); True/False mean the same.
        path: an exported step graph (.onnx, :func:`export_step_onnx`) to run instead of exporting
            ``model`` in memory; it must come from the same weights and quantisation.
    """

    def __init__(self, model: CausalAvatarPoser, *, quantize: bool | str = "int8", path: str | Path | None = None):
        import onnxruntime as ort

        model = _check_model(model)
        self.quantize = _quantize_name(quantize)
        if path is None:
            graph = step_graph(model, self.quantize)
            key = (model_fingerprint(model), self.quantize, OPSET)
        else:
            path = Path(path)
            meta = read_metadata(path)
            if meta.get("model_sha256") != model_fingerprint(model):
                raise OnnxStepError(f"{path}: exported from other weights than this model; export it again")
            if meta.get("quantize") != self.quantize:
                raise OnnxStepError(f"{path}: quantize={meta.get('quantize')!r}, but quantize={self.quantize!r} "
                                    "was asked for")
            graph = path.read_bytes()
            key = ("file", hashlib.sha256(graph).hexdigest())
        self.path = path
        self.num_inputs, self.window = model.num_inputs, model.window
        self._session = _session(key, graph)
        k, shape, layers = self.num_inputs, cache_shape(model), len(model.blocks)
        # Preallocated buffers wrapped once as OrtValues (no copies per frame). The cache ping-pongs
        # between two sets: a frame reads set p and writes set 1 - p.
        self._rotations = np.zeros((2, k, 3, 3), np.float32)
        self._positions = np.zeros((2, k, 3), np.float32)
        self._local = np.zeros((22, 3, 3), np.float32)
        self._length = [np.zeros(1, np.int64) for _ in range(2)]
        self._cache = [[np.zeros(shape, np.float32) for _ in range(2 * layers)] for _ in range(2)]  # keys, values
        value = ort.OrtValue.ortvalue_from_numpy
        fixed = {"rotations": value(self._rotations), "positions": value(self._positions)}
        local, length = value(self._local), [value(a) for a in self._length]
        cache = [[value(a) for a in arrays] for arrays in self._cache]
        self._ort_values = (fixed, local, length, cache)  # the bindings point into these buffers
        past_names, next_names = input_names(layers)[3:], output_names(layers)[2:]
        self._bindings = []
        for src in (0, 1):
            binding = self._session.io_binding()
            for name, v in [*fixed.items(), ("past_length", length[src]), *zip(past_names, cache[src])]:
                binding.bind_ortvalue_input(name, v)
            for name, v in [("local_rotations", local), ("length", length[1 - src]),
                            *zip(next_names, cache[1 - src])]:
                binding.bind_ortvalue_output(name, v)
            self._bindings.append(binding)
        self.reset()

    def reset(self) -> None:
        """Empty the key/value cache (start a new stream)."""
        self._parity = 0
        for array in self._cache[0]:
            array.fill(0.0)
        self._length[0][0] = 0

    @property
    def length(self) -> int:
        """Frames held in the cache (0 .. window-1)."""
        return int(self._length[self._parity][0])

    def __call__(self, previous: tuple[np.ndarray, np.ndarray], rotations: np.ndarray, positions: np.ndarray
                 ) -> np.ndarray:
        """Pose of this frame.

        Args:
            previous: (rotations (K,3,3), positions (K,3) [m]) of the previous frame.
            rotations: (K,3,3) global tracker rotations of this frame (trackers as ``TrackerSignals``).
            positions: (K,3) [m] world tracker positions of this frame.

        Returns:
            (22,3,3) float64 local rotations; joint 0 is the global orientation (world frame).
            A non-finite input gives a non-finite pose and leaves the cache as it was, so
            the stream goes on from the last good frame.
        """
        previous_rotations, previous_positions = previous
        rotation_shape, position_shape = self._rotations.shape[1:], self._positions.shape[1:]
        if not (np.shape(rotations) == np.shape(previous_rotations) == rotation_shape
                and np.shape(positions) == np.shape(previous_positions) == position_shape):
            raise AvatarPoserError(
                f"a {self.num_inputs}-input model needs rotations {rotation_shape} and positions {position_shape}, "
                f"got {np.shape(previous_rotations)}, {np.shape(previous_positions)} (previous) and "
                f"{np.shape(rotations)}, {np.shape(positions)}")
        self._rotations[0], self._positions[0] = previous_rotations, previous_positions
        self._rotations[1], self._positions[1] = rotations, positions
        # No RunOptions: onnxruntime 1.32 probes them for a GPU-graph key and raises (then catches)
        # an exception when it is absent, which costs about as much as a transformer block.
        self._session.run_with_iobinding(self._bindings[self._parity])
        local = self._local.astype(np.float64)
        if np.isfinite(local).all():
            self._parity = 1 - self._parity  # commit: the outputs become the next frame's cache
        return local
