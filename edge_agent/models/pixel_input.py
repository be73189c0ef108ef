"""Fold a model's input normalisation into its first convolutions, so it takes camera pixels.

MediaPipe's hand models want RGB in [0, 1]; a camera frame is BGR bytes. Scaling by 1/255 and
reversing the channels are linear, so they can be folded into the weights of every Conv that
reads the input (`W'[:, c] = W[:, 2 - c] / 255`): the model then takes the BGR pixel values
0–255; `take_image_bytes` then makes it take the crop itself, the bytes OpenCV wrote. The
result is the same function up to float rounding (checked against the unfolded model in the
tests). Only a pure scale folds exactly: an offset would change what the zero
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
        if node.op_type != "Conv" or list(node.input).index(input_name) != 0:
            raise ValueError(f"input {input_name!r} feeds {node.op_type} {node.name!r}; only "
                             "convolutions reading it directly can take the fold")
        weight_name = node.input[1]
        if weight_name not in initialisers:
            raise ValueError(f"Conv {node.name!r} has computed weights; cannot fold into them")
        if sum(weight_name in n.input for n in graph.node) > 1:
            raise ValueError(f"Conv {node.name!r} shares its weights; folding would change "
                             "the other user")
        if _group(node) != 1:
            raise ValueError(f"Conv {node.name!r} is grouped; channels cannot be reordered")
        weight = numpy_helper.to_array(initialisers[weight_name])
        if reverse_channels:
            weight = weight[:, ::-1]
        folded = np.ascontiguousarray(weight * np.asarray(scale, dtype=weight.dtype))
        initialisers[weight_name].CopyFrom(numpy_helper.from_array(folded, weight_name))
    return model


def _group(node) -> int:
    for attribute in node.attribute:
        if attribute.name == "group":
            return attribute.i
    return 1


def take_image_bytes(model, *, input_name: str):
    """`model` (NCHW float input `input_name`) → the same model taking (N, H, W, C) uint8.

    That is the crop exactly as `cv2.warpAffine` writes it, so the detector hands the session
    its crop buffer and converts nothing: the Transpose to channels first and the cast in the
    graph cost less than splitting the crop into planes in numpy. The uint8 → float32 cast is
    exact, so nothing changes numerically.
    """
    from onnx import TensorProto, helper

    graph = model.graph
    inputs = [i for i in graph.input if i.name == input_name]
    if not inputs:
        raise ValueError(f"the model has no input {input_name!r}")
    dims = [d.dim_value for d in inputs[0].type.tensor_type.shape.dim]
    if len(dims) != 4 or inputs[0].type.tensor_type.elem_type != TensorProto.FLOAT:
        raise ValueError(f"input {input_name!r} is not a 4-D float tensor")
    planar, pixels = f"{input_name}_nchw", f"{input_name}_float"
    for node in graph.node:
        for k, name in enumerate(node.input):
            if name == input_name:
                node.input[k] = pixels
    # reordered as bytes, then cast: a quarter of the memory to move
    graph.node.insert(0, helper.make_node("Cast", [planar], [pixels], to=TensorProto.FLOAT,
                                          name=f"{input_name}_to_float"))
    graph.node.insert(0, helper.make_node("Transpose", [input_name], [planar],
                                          perm=[0, 3, 1, 2], name=f"{input_name}_to_nchw"))
    n, c, h, w = dims
    inputs[0].CopyFrom(helper.make_tensor_value_info(input_name, TensorProto.UINT8,
                                                     [n, h, w, c]))
    return model

