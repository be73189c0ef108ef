"""The tflite→ONNX converter against TFLite itself (ai-edge-litert), to 1e-3 on every output.

Two layers: MediaPipe's four real models on random and real inputs, and tiny one- or two-op
models built here with the flatbuffers builder, for the cases those four do not contain (odd
sizes with SAME padding and stride 2, even kernels, dilation, depth multiplier 2, pooling over
padded borders, every RESIZE_BILINEAR mode, MEAN that keeps or drops dims, FULLY_CONNECTED on
a 4-D input, concatenation on channels).
"""

from pathlib import Path

import cv2
import flatbuffers
import numpy as np
import onnxruntime as ort
import pytest
import tflite

from edge_agent.models.provision import INPUT_LAYOUT, OUTPUT_NAMES, SOURCES
from edge_agent.models.tflite_to_onnx import UnsupportedModel, convert

litert = pytest.importorskip("ai_edge_litert.interpreter", reason="ai-edge-litert (test extra)")

TOL = 1e-3
HANDS = Path(__file__).parent / "data" / "hands"


def run_tflite(data: bytes, x: np.ndarray) -> list[np.ndarray]:
    it = litert.Interpreter(model_content=data, num_threads=1)
    it.allocate_tensors()
    it.set_tensor(it.get_input_details()[0]["index"], x)
    it.invoke()
    return [it.get_tensor(o["index"]).copy() for o in it.get_output_details()]


def run_onnx(model, x: np.ndarray) -> list[np.ndarray]:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {session.get_inputs()[0].name: x})


def assert_same(data: bytes, x: np.ndarray, **kw) -> None:
    """`input_layout="nchw"` in `kw`: the ONNX model gets the same input, channels first."""
    onnx_x = x.transpose(0, 3, 1, 2) if kw.get("input_layout") == "nchw" else x
    expected, got = run_tflite(data, x), run_onnx(convert(data, **kw), onnx_x)
    assert len(expected) == len(got)
    for k, (e, g) in enumerate(zip(expected, got)):
        assert e.shape == g.shape, f"output {k}: shape {g.shape}, tflite {e.shape}"
        diff = float(np.abs(e - g).max())
        assert diff <= TOL, f"output {k}: max |onnx - tflite| = {diff}"


# -- the real models -------------------------------------------------------------------------


def real_inputs(size: int) -> list[np.ndarray]:
    rng = np.random.default_rng(size)
    xs = [rng.random((1, size, size, 3), dtype=np.float32),
          rng.uniform(-1, 2, (1, size, size, 3)).astype(np.float32)]
    for name in ("hand_side_src.jpg", "hand_open_palm.jpg"):
        image = cv2.imread(str(HANDS / name))
        if image is not None:
            rgb = cv2.cvtColor(cv2.resize(image, (size, size)), cv2.COLOR_BGR2RGB)
            xs.append((rgb.astype(np.float32) / 255.0)[None])
    return xs


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_real_models_match_tflite(tflite_originals, name):
    data = tflite_originals[name]
    family = name.removesuffix(".tflite").rsplit("_", 1)[0]
    size = 192 if family == "palm_detection" else 224
    xs = real_inputs(size)
    assert len(xs) == 4, "the shipped hand photos are missing from tests/data/hands"
    for layout in ("nhwc", INPUT_LAYOUT):
        for x in xs:
            assert_same(data, x, output_names=OUTPUT_NAMES[family], input_names=["input"],
                        input_layout=layout)
    model = convert(data, output_names=OUTPUT_NAMES[family], input_names=["input"],
                    input_layout=INPUT_LAYOUT)
    assert [o.name for o in model.graph.output] == OUTPUT_NAMES[family]
    assert [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim] == [
        1, 3, size, size]


# -- tiny models built here ------------------------------------------------------------------

OP = tflite.BuiltinOperator
OPT = tflite.BuiltinOptions
ACT = tflite.ActivationFunctionType
F32, F16, I32 = tflite.TensorType.FLOAT32, tflite.TensorType.FLOAT16, tflite.TensorType.INT32


class TinyModel:
    """Tensors and operators, serialised as a one-subgraph .tflite flatbuffer."""

    def __init__(self) -> None:
        self.tensors: list[tuple[tuple[int, ...], int, np.ndarray | None]] = []
        self.ops: list[tuple[int, list[int], list[int], int, object]] = []

    def tensor(self, shape, data=None, ttype=F32) -> int:
        self.tensors.append((tuple(shape), ttype, data))
        return len(self.tensors) - 1

    def const(self, array, ttype=F32) -> int:
        dtype = {F32: np.float32, F16: np.float16, I32: np.int32}[ttype]
        array = np.asarray(array, dtype=dtype)
        return self.tensor(array.shape, array, ttype)

    def weights(self, array, fp16=False) -> int:
        """A float weight tensor, optionally stored as float16 behind a DEQUANTIZE."""
        if not fp16:
            return self.const(array)
        half = self.const(np.asarray(array, np.float16), F16)
        out = self.tensor(np.shape(array))
        self.op(OP.DEQUANTIZE, [half], [out])
        return out

    def op(self, code, inputs, outputs, options_type=OPT.NONE, options=None) -> None:
        self.ops.append((code, inputs, outputs, options_type, options))

    def build(self, inputs, outputs) -> bytes:
        b = flatbuffers.Builder(1024)

        def ivec(start, values):
            start(b, len(values))
            for v in reversed(values):
                b.PrependInt32(v)
            return b.EndVector()

        buffers = []
        for _, _, data in [((), 0, None)] + self.tensors:
            blob = b.CreateByteVector(data.tobytes()) if data is not None else None
            tflite.BufferStart(b)
            if blob is not None:
                tflite.BufferAddData(b, blob)
            buffers.append(tflite.BufferEnd(b))
        tensors = []
        for k, (shape, ttype, data) in enumerate(self.tensors):
            name = b.CreateString(f"t{k}")
            shp = ivec(tflite.TensorStartShapeVector, list(shape))
            tflite.TensorStart(b)
            tflite.TensorAddShape(b, shp)
            tflite.TensorAddType(b, ttype)
            tflite.TensorAddBuffer(b, k + 1 if data is not None else 0)
            tflite.TensorAddName(b, name)
            tensors.append(tflite.TensorEnd(b))
        codes = sorted({op[0] for op in self.ops})
        opcodes = []
        for code in codes:
            tflite.OperatorCodeStart(b)
            tflite.OperatorCodeAddDeprecatedBuiltinCode(b, min(code, 127))
            tflite.OperatorCodeAddBuiltinCode(b, code)
            tflite.OperatorCodeAddVersion(b, 1)
            opcodes.append(tflite.OperatorCodeEnd(b))
        operators = []
        for code, ins, outs, otype, options in self.ops:
            opts = options(b) if options else None
            iv = ivec(tflite.OperatorStartInputsVector, ins)
            ov = ivec(tflite.OperatorStartOutputsVector, outs)
            tflite.OperatorStart(b)
            tflite.OperatorAddOpcodeIndex(b, codes.index(code))
            tflite.OperatorAddInputs(b, iv)
            tflite.OperatorAddOutputs(b, ov)
            if opts is not None:
                tflite.OperatorAddBuiltinOptionsType(b, otype)
                tflite.OperatorAddBuiltinOptions(b, opts)
            operators.append(tflite.OperatorEnd(b))

        def table_vec(start, items):
            start(b, len(items))
            for item in reversed(items):
                b.PrependUOffsetTRelative(item)
            return b.EndVector()

        tv = table_vec(tflite.SubGraphStartTensorsVector, tensors)
        opv = table_vec(tflite.SubGraphStartOperatorsVector, operators)
        inv = ivec(tflite.SubGraphStartInputsVector, inputs)
        outv = ivec(tflite.SubGraphStartOutputsVector, outputs)
        tflite.SubGraphStart(b)
        tflite.SubGraphAddTensors(b, tv)
        tflite.SubGraphAddInputs(b, inv)
        tflite.SubGraphAddOutputs(b, outv)
        tflite.SubGraphAddOperators(b, opv)
        subgraph = tflite.SubGraphEnd(b)
        codes_v = table_vec(tflite.ModelStartOperatorCodesVector, opcodes)
        subs_v = table_vec(tflite.ModelStartSubgraphsVector, [subgraph])
        bufs_v = table_vec(tflite.ModelStartBuffersVector, buffers)
        desc = b.CreateString("edge-agent test model")
        tflite.ModelStart(b)
        tflite.ModelAddVersion(b, 3)
        tflite.ModelAddOperatorCodes(b, codes_v)
        tflite.ModelAddSubgraphs(b, subs_v)
        tflite.ModelAddDescription(b, desc)
        tflite.ModelAddBuffers(b, bufs_v)
        b.Finish(tflite.ModelEnd(b), file_identifier=b"TFL3")
        return bytes(b.Output())


def conv_options(padding, stride, dilation=(1, 1), act=ACT.NONE):
    def make(b):
        tflite.Conv2DOptionsStart(b)
        tflite.Conv2DOptionsAddPadding(b, padding)
        tflite.Conv2DOptionsAddStrideH(b, stride[0])
        tflite.Conv2DOptionsAddStrideW(b, stride[1])
        tflite.Conv2DOptionsAddDilationHFactor(b, dilation[0])
        tflite.Conv2DOptionsAddDilationWFactor(b, dilation[1])
        tflite.Conv2DOptionsAddFusedActivationFunction(b, act)
        return tflite.Conv2DOptionsEnd(b)
    return make


def out_size(size, k, stride, dilation, padding):
    if padding == tflite.Padding.SAME:
        return -(-size // stride)
    return (size - ((k - 1) * dilation + 1)) // stride + 1


def conv(m, x, shape, out_c, kernel, padding, stride, dilation=(1, 1), act=ACT.NONE,
         fp16=False, seed=0):
    rng = np.random.default_rng(seed)
    w = m.weights(rng.normal(size=(out_c, *kernel, shape[3])).astype(np.float32), fp16)
    bias = m.const(rng.normal(size=out_c))
    oh = out_size(shape[1], kernel[0], stride[0], dilation[0], padding)
    ow = out_size(shape[2], kernel[1], stride[1], dilation[1], padding)
    y = m.tensor((1, oh, ow, out_c))
    m.op(OP.CONV_2D, [x, w, bias], [y], OPT.Conv2DOptions,
         conv_options(padding, stride, dilation, act))
    return y, (1, oh, ow, out_c)


def rand(shape, seed=1):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


SAME, VALID = tflite.Padding.SAME, tflite.Padding.VALID


@pytest.mark.parametrize("shape,kernel,padding,stride,dilation,act,fp16", [
    ((1, 7, 9, 3), (3, 4), SAME, (2, 2), (1, 1), ACT.RELU6, False),  # odd sizes, even kernel
    ((1, 8, 8, 2), (3, 3), SAME, (1, 1), (2, 2), ACT.RELU, True),    # dilation, fp16 weights
    ((1, 9, 6, 4), (5, 3), VALID, (2, 1), (1, 2), ACT.NONE, False),
    ((1, 6, 6, 3), (2, 2), SAME, (3, 3), (1, 1), ACT.RELU_N1_TO_1, False),
])
def test_conv2d(shape, kernel, padding, stride, dilation, act, fp16):
    m = TinyModel()
    x = m.tensor(shape)
    y, _ = conv(m, x, shape, 5, kernel, padding, stride, dilation, act, fp16)
    assert_same(m.build([x], [y]), rand(shape))


@pytest.mark.parametrize("shape,kernel,padding,stride,dilation,multiplier", [
    ((1, 9, 7, 3), (3, 3), SAME, (2, 2), (1, 1), 2),
    ((1, 8, 8, 4), (5, 5), SAME, (1, 1), (2, 2), 1),
    ((1, 10, 7, 2), (3, 2), VALID, (1, 2), (1, 1), 3),
])
def test_depthwise(shape, kernel, padding, stride, dilation, multiplier):
    m = TinyModel()
    x = m.tensor(shape)
    out_c = shape[3] * multiplier
    w = m.const(rand((1, *kernel, out_c), seed=2))
    bias = m.const(rand((out_c,), seed=3))
    oh = out_size(shape[1], kernel[0], stride[0], dilation[0], padding)
    ow = out_size(shape[2], kernel[1], stride[1], dilation[1], padding)
    y = m.tensor((1, oh, ow, out_c))

    def options(b):
        tflite.DepthwiseConv2DOptionsStart(b)
        tflite.DepthwiseConv2DOptionsAddPadding(b, padding)
        tflite.DepthwiseConv2DOptionsAddStrideH(b, stride[0])
        tflite.DepthwiseConv2DOptionsAddStrideW(b, stride[1])
        tflite.DepthwiseConv2DOptionsAddDilationHFactor(b, dilation[0])
        tflite.DepthwiseConv2DOptionsAddDilationWFactor(b, dilation[1])
        tflite.DepthwiseConv2DOptionsAddDepthMultiplier(b, multiplier)
        tflite.DepthwiseConv2DOptionsAddFusedActivationFunction(b, ACT.RELU)
        return tflite.DepthwiseConv2DOptionsEnd(b)

    m.op(OP.DEPTHWISE_CONV_2D, [x, w, bias], [y], OPT.DepthwiseConv2DOptions, options)
    assert_same(m.build([x], [y]), rand(shape))


@pytest.mark.parametrize("code,shape,kernel,padding,stride", [
    (OP.MAX_POOL_2D, (1, 7, 7, 4), (3, 3), SAME, (2, 2)),
    (OP.MAX_POOL_2D, (1, 9, 8, 2), (2, 2), VALID, (2, 2)),
    (OP.AVERAGE_POOL_2D, (1, 7, 6, 3), (3, 3), SAME, (2, 2)),  # padded cells not averaged
])
def test_pooling(code, shape, kernel, padding, stride):
    m = TinyModel()
    x = m.tensor(shape)
    oh = out_size(shape[1], kernel[0], stride[0], 1, padding)
    ow = out_size(shape[2], kernel[1], stride[1], 1, padding)
    y = m.tensor((1, oh, ow, shape[3]))

    def options(b):
        tflite.Pool2DOptionsStart(b)
        tflite.Pool2DOptionsAddPadding(b, padding)
        tflite.Pool2DOptionsAddStrideH(b, stride[0])
        tflite.Pool2DOptionsAddStrideW(b, stride[1])
        tflite.Pool2DOptionsAddFilterHeight(b, kernel[0])
        tflite.Pool2DOptionsAddFilterWidth(b, kernel[1])
        return tflite.Pool2DOptionsEnd(b)

    m.op(code, [x], [y], OPT.Pool2DOptions, options)
    # negative inputs: a max pool that counted zero padding would differ at the borders
    assert_same(m.build([x], [y]), rand(shape) - 3.0)


@pytest.mark.parametrize("align_corners,half_pixel", [(False, True), (True, False),
                                                      (False, False)])
def test_resize_bilinear(align_corners, half_pixel):
    m = TinyModel()
    shape = (1, 5, 4, 2)
    x = m.tensor(shape)
    h, _ = conv(m, x, shape, 3, (1, 1), SAME, (1, 1))  # NCHW inside the graph
    size = m.const([9, 7], I32)
    y = m.tensor((1, 9, 7, 3))

    def options(b):
        tflite.ResizeBilinearOptionsStart(b)
        tflite.ResizeBilinearOptionsAddAlignCorners(b, align_corners)
        tflite.ResizeBilinearOptionsAddHalfPixelCenters(b, half_pixel)
        return tflite.ResizeBilinearOptionsEnd(b)

    m.op(OP.RESIZE_BILINEAR, [h, size], [y], OPT.ResizeBilinearOptions, options)
    assert_same(m.build([x], [y]), rand(shape))


@pytest.mark.parametrize("axes,keep,out_shape", [
    ([1, 2], True, (1, 1, 1, 3)), ([1, 2], False, (1, 3)),
    ([1], False, (1, 5, 3)),  # reducing H alone: NCHW would leave C before W
    ([3], False, (1, 4, 5)),
])
def test_mean(axes, keep, out_shape):
    m = TinyModel()
    shape = (1, 4, 5, 2)
    x = m.tensor(shape)
    h, _ = conv(m, x, shape, 3, (1, 1), SAME, (1, 1))
    y = m.tensor(out_shape)

    def options(b):
        tflite.ReducerOptionsStart(b)
        tflite.ReducerOptionsAddKeepDims(b, keep)
        return tflite.ReducerOptionsEnd(b)

    m.op(OP.MEAN, [h, m.const(axes, I32)], [y], OPT.ReducerOptions, options)
    assert_same(m.build([x], [y]), rand(shape))


def test_fully_connected_on_a_4d_input_after_conv_and_prelu():
    m = TinyModel()
    shape = (1, 3, 2, 2)
    x = m.tensor(shape)
    h, hshape = conv(m, x, shape, 4, (3, 3), SAME, (1, 1))
    p = m.tensor(hshape)
    m.op(OP.PRELU, [h, m.weights(rand((1, 1, 4), seed=5) * 2, fp16=True)], [p])
    w = m.const(rand((5, int(np.prod(hshape))), seed=6))
    y = m.tensor((1, 5))

    def options(b):
        tflite.FullyConnectedOptionsStart(b)
        tflite.FullyConnectedOptionsAddFusedActivationFunction(b, ACT.NONE)
        return tflite.FullyConnectedOptionsEnd(b)

    m.op(OP.FULLY_CONNECTED, [p, w, m.const(rand((5,), seed=7))], [y],
         OPT.FullyConnectedOptions, options)
    assert_same(m.build([x], [y]), rand(shape))


def test_pad_concat_add_logistic_reshape_chain():
    m = TinyModel()
    shape = (1, 4, 4, 2)
    x = m.tensor(shape)
    a, _ = conv(m, x, shape, 3, (3, 3), SAME, (1, 1), seed=1)
    padded = m.tensor((1, 5, 7, 3))
    m.op(OP.PAD, [a, m.const([[0, 0], [1, 0], [2, 1], [0, 0]], I32)], [padded])
    b_, _ = conv(m, x, shape, 2, (2, 4), VALID, (1, 1), seed=2)  # -> 1x3x1x2
    b_pad = m.tensor((1, 5, 7, 2))
    m.op(OP.PAD, [b_, m.const([[0, 0], [1, 1], [3, 3], [0, 0]], I32)], [b_pad])
    cat = m.tensor((1, 5, 7, 5))

    def concat_options(b):
        tflite.ConcatenationOptionsStart(b)
        tflite.ConcatenationOptionsAddAxis(b, -1)
        return tflite.ConcatenationOptionsEnd(b)

    m.op(OP.CONCATENATION, [padded, b_pad], [cat], OPT.ConcatenationOptions, concat_options)
    added = m.tensor((1, 5, 7, 5))

    def add_options(b):
        tflite.AddOptionsStart(b)
        tflite.AddOptionsAddFusedActivationFunction(b, ACT.RELU)
        return tflite.AddOptionsEnd(b)

    m.op(OP.ADD, [cat, m.const(rand((5,), seed=8))], [added], OPT.AddOptions, add_options)
    sig = m.tensor((1, 5, 7, 5))
    m.op(OP.LOGISTIC, [added], [sig])
    flat = m.tensor((1, 35, 5))
    m.op(OP.RESHAPE, [sig, m.const([1, -1, 5], I32)], [flat])
    assert_same(m.build([x], [flat]), rand(shape))


def test_an_unsupported_operator_is_named():
    m = TinyModel()
    x = m.tensor((1, 4))
    y = m.tensor((1, 4))
    m.op(OP.EXP, [x], [y])
    with pytest.raises(UnsupportedModel, match="EXP"):
        convert(m.build([x], [y]))
