"""Folding the input normalisation into the first convolution: same model, camera pixels in."""

import numpy as np
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from edge_agent import models
from edge_agent.models.pixel_input import fold_pixel_input, take_image_bytes
from edge_agent.models.provision import INPUT_LAYOUT, OUTPUT_NAMES, PIXEL_SCALE, SOURCES
from edge_agent.models.tflite_to_onnx import convert


def run(model, x):
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {"input": x})


def conv_model(*, group=1, first_op="Conv", channels=3, strides=(1, 1), pads=(1, 1, 1, 1),
               **conv_attrs):
    rng = np.random.default_rng(0)
    weight = rng.normal(size=(4 * group, channels // group, 3, 3)).astype(np.float32)
    bias = rng.normal(size=(4 * group,)).astype(np.float32)
    nodes = [helper.make_node("Conv", ["x0", "w", "b"], ["y"], group=group, strides=strides,
                              **({"pads": pads} if pads else {}), **conv_attrs)]
    if first_op == "Conv":
        nodes[0].input[0] = "input"
    else:
        nodes.insert(0, helper.make_node(first_op, ["input"], ["x0"]))
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("input", TensorProto.FLOAT,
                                                   [1, channels, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [numpy_helper.from_array(weight, "w"), numpy_helper.from_array(bias, "b")])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_a_folded_conv_on_bgr_bytes_equals_the_original_on_normalised_rgb():
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, (1, 3, 8, 8)).astype(np.float32)
    expected = run(conv_model(), bgr[:, ::-1] / 255.0)[0]
    folded = fold_pixel_input(conv_model(), input_name="input", scale=1 / 255,
                              reverse_channels=True)
    got = run(folded, bgr)[0]
    # everywhere, the padded border included: zero padding means pixel value 0 in both
    assert np.abs(got - expected).max() < 1e-5


@pytest.mark.parametrize("kw, message", [
    ({"first_op": "Relu"}, "feeds Relu"),
    ({"group": 3}, "grouped"),
])
def test_a_model_the_fold_does_not_fit_is_refused(kw, message):
    with pytest.raises(ValueError, match=message):
        fold_pixel_input(conv_model(**kw), input_name="input", scale=1 / 255,
                         reverse_channels=True)


@pytest.mark.parametrize("conv", [
    {},
    {"strides": (2, 2), "pads": (0, 0, 1, 1)},  # TFLite's SAME at stride 2: pad after only
    {"strides": (1, 2), "pads": (2, 1, 0, 3)},
])
def test_a_model_taking_image_bytes_equals_the_planar_float_one(conv):
    bgr = np.random.default_rng(3).integers(0, 256, (1, 8, 8, 3), dtype=np.uint8)
    planar = np.ascontiguousarray(bgr.transpose(0, 3, 1, 2), np.float32)
    expected = run(conv_model(**conv), planar)[0]
    bytes_in = take_image_bytes(conv_model(**conv), input_name="input")
    shape = bytes_in.graph.input[0].type.tensor_type.shape
    assert [d.dim_value for d in shape.dim] == [1, 8, 8, 3]
    got = run(bytes_in, bgr)[0]
    assert got.shape == expected.shape
    assert np.abs(got - expected).max() < 1e-4 * np.abs(expected).max()


@pytest.mark.parametrize("kw, message", [
    ({"first_op": "Relu"}, "feeds Relu"),
    ({"group": 3}, "grouped or dilated"),
    ({"dilations": (2, 2)}, "grouped or dilated"),
    ({"pads": None, "auto_pad": "SAME_UPPER"}, "pads automatically"),
])
def test_only_a_plain_conv_can_read_image_bytes(kw, message):
    with pytest.raises(ValueError, match=message):
        take_image_bytes(conv_model(**kw), input_name="input")


def test_only_a_4d_float_input_can_take_image_bytes():
    with pytest.raises(ValueError, match="no input 'pixels'"):
        take_image_bytes(conv_model(), input_name="pixels")
    with pytest.raises(ValueError, match="not a 4-D float"):
        take_image_bytes(take_image_bytes(conv_model(), input_name="input"), input_name="input")


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_the_provisioned_models_are_the_converted_ones_taking_pixels(tflite_originals, name):
    stem = name.removesuffix(".tflite")
    family = stem.rsplit("_", 1)[0]
    size = 192 if family == "palm_detection" else 224
    converted = convert(tflite_originals[name], output_names=OUTPUT_NAMES[family],
                        input_names=["input"], graph_name=stem, input_layout=INPUT_LAYOUT)
    provisioned = ort.InferenceSession(str(models.model_path(f"{stem}.onnx")),
                                       providers=["CPUExecutionProvider"])
    bgr = np.random.default_rng(2).integers(0, 256, (1, size, size, 3), dtype=np.uint8)
    rgb = bgr[..., ::-1].transpose(0, 3, 1, 2).astype(np.float32) * np.float32(PIXEL_SCALE)
    expected = run(converted, np.ascontiguousarray(rgb))
    got = provisioned.run(None, {"input": bgr})
    for e, g in zip(expected, got):
        assert np.abs(e - g).max() <= 1e-3 * max(1.0, float(np.abs(e).max()))
