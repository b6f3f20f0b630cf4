"""Tests of avatarposer.learn.onnx_step: the exported step graph, run by onnxruntime, equals the torch model."""
from __future__ import annotations

import json
import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from avatarposer import cli
from avatarposer.headset.features import TrackerSignals, tracker_features
from avatarposer.learn.predictor import Predictor
from avatarposer.learn.networks import build_model
from avatarposer.learn.checkpoint import load_checkpoint, save_weights
from avatarposer.data.motion import Motion
from avatarposer.learn.onnx_step import (OnnxStep, OnnxStepError, cache_shape, export_step_onnx, input_names,
                                         output_names, read_metadata, session_options, step_graph)
from avatarposer.geometry.skeleton import NEUTRAL_REST_JOINTS
from avatarposer.data.synthetic import synthetic_motion


FP32_TOLERANCE = 1e-4  # rotation-matrix entries, fp32 graph vs torch
INT8_TOLERANCE = 0.03  # int8 block weights; the shipped model measured 1.2e-2 on 30 held-out clips


def _signals(frames=70, seed=0, num_inputs=3) -> TrackerSignals:
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / 60
    poses = 0.3 * np.sin(2 * np.pi * (0.5 + rng.random((1, 22, 3))) * t + 6 * rng.random((1, 22, 3)))
    poses[:, 0] = (math.pi / 2, 0, 0)
    poses[:, 0, 2] = 0.8 * t[:, 0, 0]  # the root turns: the heading frame changes
    trans = np.concatenate([0.8 * t[:, 0], 0.3 * t[:, 0], 0.9 + 0 * t[:, 0]], -1)
    return TrackerSignals.from_motion(Motion(poses, trans, NEUTRAL_REST_JOINTS, 60), num_inputs)


def _small_model(num_inputs=3, seed=0, **args):
    torch.manual_seed(seed)
    net = build_model("default", num_inputs, embed_dim=32, num_heads=4, ff_dim=64, window=8, **args)
    dim = net.feature_mean.shape[0]
    net.set_normalization(0.1 * torch.randn(dim), 0.5 + torch.rand(dim))  # trained-looking buffers
    with torch.no_grad():
        net.relative_bias.normal_()
    return net.eval()


def _torch_poses(model, signals) -> np.ndarray:
    """(T-1,22,3,3) poses of frames 1.. from the torch model (Predictor.predict, key/value cache)."""
    rot = torch.as_tensor(signals.rotations, dtype=torch.float32)
    pos = torch.as_tensor(signals.positions, dtype=torch.float32)
    return Predictor(model).predict(tracker_features(rot, pos)).double().numpy()


def _step_poses(step, signals, start=1, stop=None) -> np.ndarray:
    r, p = signals.rotations, signals.positions
    return np.stack([step((r[t - 1], p[t - 1]), r[t], p[t]) for t in range(start, stop or len(p))])


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint("default").model


@pytest.mark.parametrize("num_inputs, args", [(3, {}), (4, {}), (3, {"stabilizer": False})],
                         ids=["3-inputs", "4-inputs", "no-stabilizer"])
def test_fp32_step_equals_the_torch_model_past_the_window(num_inputs, args):
    model = _small_model(num_inputs, **args)
    signals = _signals(40, num_inputs=num_inputs)  # 39 poses, window 8: the cache wraps many times
    step = OnnxStep(model, quantize="none")
    got = _step_poses(step, signals)
    np.testing.assert_allclose(got, _torch_poses(model, signals), rtol=0, atol=FP32_TOLERANCE)
    assert got.dtype == np.float64 and got.shape == (39, 22, 3, 3)
    assert step.length == model.window - 1


def test_int8_quantizes_the_block_weights_only():
    model = _small_model(seed=1)
    graph = onnx.load_from_string(step_graph(model, "int8"))
    int8 = [i for i in graph.graph.initializer
            if i.data_type == onnx.TensorProto.INT8 and i.name.endswith("_quantized")]
    # qkv, proj and the two MLP layers of each block; the embedding and the heads stay fp32.
    blocks = [m.weight for b in model.blocks for m in (b.qkv, b.proj, b.mlp[0], b.mlp[2])]
    assert sorted(math.prod(i.dims) for i in int8) == sorted(w.numel() for w in blocks)
    signals = _signals(30, seed=1)
    got = _step_poses(OnnxStep(model, quantize="int8"), signals)
    error = np.abs(got - _torch_poses(model, signals)).max()
    # Random tiny weights quantise far worse than trained ones (shipped model: INT8_TOLERANCE);
    # a broken cache or mask gives errors near 1. 0.33 with 7-bit weights on an AVX2 CPU without
    # VNNI; 1.5 there with full-range weights (saturation).
    assert 0 < error < 0.5
    np.testing.assert_allclose(np.linalg.det(got), 1.0, atol=1e-5)  # still rotations


def test_reset_starts_a_new_stream():
    model = _small_model()
    signals = _signals(30)
    step = OnnxStep(model, quantize="none")
    first = _step_poses(step, signals, stop=12)
    _step_poses(step, signals, start=12)  # fill and wrap the cache
    step.reset()
    assert step.length == 0
    np.testing.assert_array_equal(_step_poses(step, signals, stop=12), first)


def test_a_non_finite_frame_leaves_the_cache_as_it_was():
    model = _small_model()
    signals = _signals(20)
    step, clean = OnnxStep(model, quantize="none"), OnnxStep(model, quantize="none")
    r, p = signals.rotations, signals.positions
    _step_poses(step, signals, stop=10)
    _step_poses(clean, signals, stop=10)
    bad = p[10].copy()
    bad[1, 0] = np.nan
    assert not np.isfinite(step((r[9], p[9]), r[10], bad)).all()
    assert step.length == clean.length
    np.testing.assert_array_equal(step((r[9], p[9]), r[10], p[10]), clean((r[9], p[9]), r[10], p[10]))


def test_shipped_model_fp32_and_int8(shipped):
    signals = TrackerSignals.from_motion(synthetic_motion("turn", seconds=1.5))  # 90 frames > window 40
    reference = _torch_poses(shipped, signals)
    fp32 = _step_poses(OnnxStep(shipped, quantize="none"), signals)
    np.testing.assert_allclose(fp32, reference, rtol=0, atol=FP32_TOLERANCE)
    int8 = _step_poses(OnnxStep(shipped, quantize=True), signals)
    assert np.abs(int8 - reference).max() < INT8_TOLERANCE


def test_exported_file_runs_in_plain_onnxruntime_as_documented(tmp_path):
    # What an engine does: feed the outputs back as the next inputs, nothing else.
    model = _small_model(4)
    path = export_step_onnx(model, tmp_path / "step.onnx", quantize="none")
    onnx.checker.check_model(onnx.load(path))
    meta = read_metadata(path)
    layers = int(meta["num_layers"])
    assert (meta["quantize"], meta["num_inputs"], meta["window"]) == ("none", "4", "8")
    assert json.loads(meta["cache_shape"]) == list(cache_shape(model)) == [1, 4, 7, 8]
    assert set(json.loads(meta["inputs"])) == {"rotations", "positions", "past_length", "past_key_<i>",
                                               "past_value_<i>"}
    session = ort.InferenceSession(path, session_options(), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == input_names(layers)
    assert [o.name for o in session.get_outputs()] == output_names(layers)
    types = {i.name: (i.type, i.shape) for i in session.get_inputs()}
    assert types["rotations"] == ("tensor(float)", [2, 4, 3, 3])
    assert types["past_length"] == ("tensor(int64)", [1])
    assert types["past_key_0"] == ("tensor(float)", [1, 4, 7, 8])

    signals = _signals(25, num_inputs=4)
    feeds = {name: np.zeros(cache_shape(model), np.float32) for name in input_names(layers)[3:]}
    feeds["past_length"] = np.zeros(1, np.int64)
    got, lengths = [], []
    for t in range(1, 25):
        feeds["rotations"] = signals.rotations[t - 1:t + 1].astype(np.float32)
        feeds["positions"] = signals.positions[t - 1:t + 1].astype(np.float32)
        out = dict(zip(output_names(layers), session.run(None, feeds)))
        got.append(out["local_rotations"])
        lengths.append(int(out["length"][0]))
        feeds["past_length"] = out["length"]
        for name in output_names(layers)[2:]:
            feeds[f"past_{name}"] = out[name]
    assert lengths == [min(t, 7) for t in range(1, 25)]
    np.testing.assert_allclose(np.stack(got), _torch_poses(model, signals), rtol=0, atol=FP32_TOLERANCE)
    # OnnxStep runs the same file.
    np.testing.assert_allclose(_step_poses(OnnxStep(model, quantize="none", path=path), signals), np.stack(got),
                               rtol=0, atol=1e-6)


def test_loading_a_file_checks_that_it_fits(tmp_path):
    model, other = _small_model(seed=0), _small_model(seed=1)
    path = export_step_onnx(model, tmp_path / "step.onnx", quantize="int8")
    assert read_metadata(path)["quantize"] == "int8"
    with pytest.raises(OnnxStepError, match="other weights"):
        OnnxStep(other, quantize="int8", path=path)
    with pytest.raises(OnnxStepError, match="quantize='int8', but quantize='none'"):
        OnnxStep(model, quantize="none", path=path)
    foreign = tmp_path / "foreign.onnx"
    foreign.write_bytes(b"not a protobuf at all")
    with pytest.raises(OnnxStepError, match="foreign.onnx: cannot read as an ONNX model"):
        OnnxStep(model, path=foreign)
    plain = tmp_path / "plain.onnx"
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g",
                                   [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
                                   [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])])
    onnx.save(onnx.helper.make_model(graph), plain)
    with pytest.raises(OnnxStepError, match="plain.onnx: not an avatarposer step graph"):
        read_metadata(plain)
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        OnnxStep(model, path=tmp_path / "missing.onnx")


def test_bad_models_options_and_inputs():
    with pytest.raises(OnnxStepError, match="needs the causal model"):
        OnnxStep(build_model("avatarposer", 3, embed_dim=32, num_heads=4, ff_dim=64))
    with pytest.raises(OnnxStepError, match="pelvis-regression"):
        OnnxStep(build_model("default", 3, embed_dim=32, num_heads=4, ff_dim=64, regress_pelvis=True))
    model = _small_model()
    with pytest.raises(OnnxStepError, match="quantize must be one of none, int8"):
        OnnxStep(model, quantize="fp16")
    step = OnnxStep(model, quantize="none")
    signals = _signals(3)
    with pytest.raises(ValueError, match=r"needs rotations \(3, 3, 3\) and positions \(3, 3\)"):
        step((signals.rotations[0], signals.positions[0]), signals.rotations[1, 0], signals.positions[1])


def test_export_onnx_command(tmp_path, capsys):
    model = _small_model()
    checkpoint = save_weights(model, tmp_path / "small.pt")
    out = tmp_path / "engine" / "small.onnx"
    assert cli.main(["export-onnx", "--checkpoint", str(checkpoint), "--out", str(out), "--quantize", "none",
                     "--opset", "15"]) == 0
    printed = capsys.readouterr().out
    assert "quantize=none, opset 15" in printed and "past_key_0" in printed and "max |difference|" in printed
    assert (read_metadata(out)["quantize"], read_metadata(out)["opset"]) == ("none", "15")
    assert {o.domain: o.version for o in onnx.load(out).opset_import}[""] == 15  # no LayerNormalization op
    assert [p.name for p in out.parent.iterdir()] == ["small.onnx"]  # no temporary file left behind
    signals = _signals(20)
    np.testing.assert_allclose(_step_poses(OnnxStep(model, quantize="none", path=out), signals),
                               _torch_poses(model, signals), rtol=0, atol=FP32_TOLERANCE)
    assert cli.main(["export-onnx", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "x.txt")]) == 2
    assert "must end in .onnx" in capsys.readouterr().err
