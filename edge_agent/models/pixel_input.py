"""Fold a model's input normalisation into its first convolutions, so it takes camera pixels.

MediaPipe's hand models want RGB in [0, 1]; a camera frame is BGR bytes. Scaling by 1/255 and
reversing the channels are linear, so they can be folded into the weights of every Conv that
reads the input (`W'[:, c] = W[:, 2 - c] / 255`): the model then takes the BGR pixel values
0–255, and `take_image_bytes` then has those convolutions read the crop's bytes as OpenCV
wrote them. The result is the same function up to float rounding (checked against the unfolded
model in the tests). Only a pure scale folds exactly: an offset would change what the zero
padding of those convolutions stands for, so `fold_pixel_input` takes a scale and no offset.
"""

from __future__ import annotations

import numpy as np


def fold_pixel_input(model, *, input_name: str, scale: float, reverse_channels: bool):
    """`model` (onnx.ModelProto, NCHW input `input_name`) taking `x * scale`, reordered, → raw x.

    Raises ValueError when something other than a Conv reads the input, or a Conv's weights
    are not an initialiser (then the fold cannot be done by editing constants).
    """
    from onnx import numpy_helper

    graph = model.graph
    consumers = [n for n in graph.node if input_name in n.input]
    if not consumers:
        raise ValueError(f"no node reads the input {input_name!r}")
    initialisers = {i.name: i for i in graph.initializer}
    for node in consumers:
        weight_name = _own_conv_weights(node, graph, initialisers, input_name, "take the fold")
        if _group(node) != 1:
            raise ValueError(f"Conv {node.name!r} is grouped; channels cannot be reordered")
        weight = numpy_helper.to_array(initialisers[weight_name])
        if reverse_channels:
            weight = weight[:, ::-1]
        folded = np.ascontiguousarray(weight * np.asarray(scale, dtype=weight.dtype))
        initialisers[weight_name].CopyFrom(numpy_helper.from_array(folded, weight_name))
    return model



def _own_conv_weights(node, graph, initialisers: dict, input_name: str, doing: str) -> str:
    """The weights' name of `node`, a Conv reading `input_name` first whose weights are
    constants of its own: only those can be rewritten for a new input without touching
    anything else."""
    if node.op_type != "Conv" or list(node.input).index(input_name) != 0:
        raise ValueError(f"input {input_name!r} feeds {node.op_type} {node.name!r}; only "
                         f"convolutions reading it directly can {doing}")
    weight_name = node.input[1]
    if weight_name not in initialisers:
        raise ValueError(f"Conv {node.name!r} has computed weights; cannot rewrite them")
    if sum(weight_name in n.input for n in graph.node) > 1:
        raise ValueError(f"Conv {node.name!r} shares its weights; rewriting them would change "
                         "the other user")
    return weight_name

def _group(node) -> int:
    for attribute in node.attribute:
        if attribute.name == "group":
            return attribute.i
    return 1


def take_image_bytes(model, *, input_name: str):
    """`model` (NCHW float input `input_name`) → the same model taking (N, H, W, C) uint8.

    That is the crop exactly as `cv2.warpAffine` writes it, so the detector hands the session
    its crop buffer and converts nothing, and the graph does not reorder it either: a row of
    channels-last bytes is one row of W·C values, and a convolution over C channels with a
    kh × kw kernel at stride (sh, sw) is the same sum as a one-channel convolution over those
    rows with a kh × (kw·C) kernel at stride (sh, sw·C), its weights interleaved the same way
    (`W'[o, 0, y, C·x + c] = W[o, c, y, x]`). The reshape to rows is free and the uint8 →
    float32 cast exact, so only the order of the additions changes.

    Raises ValueError when something other than an ungrouped, undilated Conv with explicit
    padding reads the input.
    """
    from onnx import TensorProto, helper, numpy_helper

    graph = model.graph
    inputs = [i for i in graph.input if i.name == input_name]
    if not inputs:
        raise ValueError(f"the model has no input {input_name!r}")
    dims = [d.dim_value for d in inputs[0].type.tensor_type.shape.dim]
    if len(dims) != 4 or inputs[0].type.tensor_type.elem_type != TensorProto.FLOAT:
        raise ValueError(f"input {input_name!r} is not a 4-D float tensor")
    n, c, h, w = dims
    initialisers = {i.name: i for i in graph.initializer}
    rows = f"{input_name}_rows"
    for consumer in [node for node in graph.node if input_name in node.input]:
        _widen(consumer, graph, initialisers, c, input_name)
        consumer.input[0] = f"{rows}_float"
    shape = f"{rows}_shape"
    graph.initializer.append(numpy_helper.from_array(np.array([n, 1, h, w * c], np.int64),
                                                     shape))
    graph.node.insert(0, helper.make_node("Cast", [rows], [f"{rows}_float"],
                                          to=TensorProto.FLOAT, name=f"{rows}_to_float"))
    graph.node.insert(0, helper.make_node("Reshape", [input_name, shape], [rows],
                                          name=f"{input_name}_to_rows"))
    inputs[0].CopyFrom(helper.make_tensor_value_info(input_name, TensorProto.UINT8,
                                                     [n, h, w, c]))
    return model


def _widen(node, graph, initialisers: dict, channels: int, input_name: str) -> None:
    """Turn `node`, a Conv over `channels` planes, into the same Conv over interleaved rows."""
    from onnx import helper, numpy_helper

    weight_name = _own_conv_weights(node, graph, initialisers, input_name, "read image bytes")
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    if _group(node) != 1 or any(d != 1 for d in attrs.get("dilations", [1, 1])):
        raise ValueError(f"Conv {node.name!r} is grouped or dilated; its channels cannot be "
                         "interleaved into rows")
    if attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
        raise ValueError(f"Conv {node.name!r} pads automatically; rows need explicit pads")
    weight = numpy_helper.to_array(initialisers[weight_name])
    out, _, kh, kw = weight.shape
    wide = np.ascontiguousarray(weight.transpose(0, 2, 3, 1).reshape(out, 1, kh, kw * channels))
    initialisers[weight_name].CopyFrom(numpy_helper.from_array(wide, weight_name))
    sh, sw = attrs.get("strides", [1, 1])
    top, left, bottom, right = attrs.get("pads", [0, 0, 0, 0])
    del node.attribute[:]
    node.attribute.extend([
        helper.make_attribute("kernel_shape", [kh, kw * channels]),
        helper.make_attribute("strides", [sh, sw * channels]),
        helper.make_attribute("pads", [top, left * channels, bottom, right * channels]),
    ])
