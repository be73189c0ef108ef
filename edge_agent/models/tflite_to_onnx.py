"""Our own TFLite → ONNX converter for float models, built on the `tflite` flatbuffer parser.

Why not tf2onnx: it needs TensorFlow (hundreds of MB) to convert four small models once. This
converter reads the flatbuffer directly and maps each operator to ONNX, covering the operators
of MediaPipe's palm-detection and hand-landmark models (lite and full) and a few neighbours;
anything else raises `UnsupportedModel` naming the operator, rather than producing a wrong graph.

Layout: TFLite is NHWC, ONNX convolutions are NCHW. Every 4-D activation is kept in NCHW inside
the graph (so onnxruntime can fuse Conv+Add+Relu without transposes), constants are transposed
at conversion time, and a Transpose is emitted only where an operator's meaning depends on the
layout and its input is in the other one (RESHAPE of the detector heads, FULLY_CONNECTED). Graph
outputs keep the TFLite shapes; inputs too, unless `input_layout="nchw"` asks for channels-first
inputs (what `onnx-hands` feeds, saving a transpose per inference).

Exactness: SAME padding is computed as TFLite does (extra row/column at the end), dilation and
depth multiplier are honoured, fused activations become explicit nodes, float16 weights behind
DEQUANTIZE are folded to float32 initialisers, and RESIZE_BILINEAR's align_corners /
half_pixel_centers map to ONNX's coordinate transformation modes.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from . import CONVERTER_VERSION

OPSET = 17

_NHWC_TO_NCHW = (0, 3, 1, 2)
_NCHW_TO_NHWC = (0, 2, 3, 1)


class UnsupportedModel(ValueError):
    """The tflite model uses something this converter does not translate."""


@dataclass
class _Tensor:
    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    const: np.ndarray | None


def convert(tflite_bytes: bytes, *, output_names: Sequence[str] | None = None,
            input_names: Sequence[str] | None = None, graph_name: str = "model",
            input_layout: str = "nhwc"):
    """Convert a float TFLite model to an `onnx.ModelProto` (checked by `onnx.checker`).

    `input_layout="nchw"` declares 4-D inputs channels-first, the layout
    `pixel_input.fold_pixel_input` and `take_image_bytes` work on, without a leading Transpose.
    """
    import onnx

    if input_layout not in ("nhwc", "nchw"):
        raise ValueError(f"input_layout must be nhwc or nchw, not {input_layout!r}")
    model = _Converter(tflite_bytes, output_names=output_names, input_names=input_names,
                       graph_name=graph_name, input_layout=input_layout).run()
    onnx.checker.check_model(model, full_check=True)
    return model


class _Converter:
    def __init__(self, data: bytes, *, output_names, input_names, graph_name: str,
                 input_layout: str = "nhwc") -> None:
        import tflite

        self.tfl = tflite
        self.data = data
        self.model = tflite.Model.GetRootAsModel(data, 0)
        if self.model.SubgraphsLength() != 1:
            raise UnsupportedModel(f"expected one subgraph, found {self.model.SubgraphsLength()}")
        self.graph = self.model.Subgraphs(0)
        self.graph_name = graph_name
        self.input_layout = input_layout
        self.output_names = list(output_names) if output_names else None
        self.input_names = list(input_names) if input_names else None
        self.op_names = {v: k for k, v in vars(tflite.BuiltinOperator).items()
                         if not k.startswith("_")}
        self.type_names = {v: k for k, v in vars(tflite.TensorType).items()
                           if not k.startswith("_")}
        self.nodes: list = []
        self.initializers: list = []
        self.tensors = [self._read_tensor(i) for i in range(self.graph.TensorsLength())]
        # onnx value name of tensor i in a given layout ("nchw" or "native")
        self.values: dict[tuple[int, str], str] = {}
        self.layout: dict[int, str] = {}
        self._uid = 0

    # -- reading the flatbuffer ------------------------------------------------------------

    def _read_tensor(self, index: int) -> _Tensor:
        t = self.graph.Tensors(index)
        type_name = self.type_names.get(t.Type(), str(t.Type()))
        dtypes = {"FLOAT32": np.float32, "FLOAT16": np.float16, "INT32": np.int32,
                  "INT64": np.int64, "UINT8": np.uint8, "INT8": np.int8}
        if type_name not in dtypes:
            raise UnsupportedModel(f"tensor {t.Name()!r} has type {type_name}")
        if t.Quantization() is not None and t.Quantization().ScaleLength() and type_name in (
                "UINT8", "INT8"):
            raise UnsupportedModel(f"tensor {t.Name()!r} is quantised ({type_name}); only float "
                                   "models (float16 weights allowed) are supported")
        shape = tuple(int(d) for d in t.ShapeAsNumpy()) if t.ShapeLength() else ()
        buf = self.model.Buffers(t.Buffer())
        const = None
        if buf is not None and buf.DataLength() > 0:
            raw = buf.DataAsNumpy().tobytes()
            const = np.frombuffer(raw, dtype=dtypes[type_name]).reshape(shape).copy()
        elif buf is not None and hasattr(buf, "Offset") and buf.Offset() > 1:
            raw = self.data[buf.Offset():buf.Offset() + buf.Size()]
            const = np.frombuffer(raw, dtype=dtypes[type_name]).reshape(shape).copy()
        name = t.Name().decode("utf-8", "replace") if t.Name() else f"tensor{index}"
        return _Tensor(name=name, shape=shape, dtype=np.dtype(dtypes[type_name]), const=const)

    def _inputs(self) -> list[int]:
        return [self.graph.Inputs(i) for i in range(self.graph.InputsLength())]

    def _outputs(self) -> list[int]:
        return [self.graph.Outputs(i) for i in range(self.graph.OutputsLength())]

    def _options(self, op, cls_name: str):
        table = op.BuiltinOptions()
        if table is None:
            return None
        opts = getattr(self.tfl, cls_name)()
        opts.Init(table.Bytes, table.Pos)
        return opts

    # -- building the onnx graph -----------------------------------------------------------

    def _name(self, hint: str) -> str:
        self._uid += 1
        safe = "".join(c if c.isalnum() or c in "_./" else "_" for c in hint)
        return f"{safe}__{self._uid}"

    def _node(self, op_type: str, inputs: list[str], outputs: list[str] | None = None,
              hint: str = "", **attrs) -> str:
        from onnx import helper

        outputs = outputs or [self._name(hint or op_type)]
        self.nodes.append(helper.make_node(op_type, inputs, outputs,
                                           name=self._name(f"{op_type}_{hint}"), **attrs))
        return outputs[0]

    def _const(self, array: np.ndarray, hint: str) -> str:
        from onnx import numpy_helper

        name = self._name(hint)
        self.initializers.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def _is_const(self, index: int) -> bool:
        return self.tensors[index].const is not None

    def _get(self, index: int, layout: str) -> str:
        """onnx value of tensor `index` in `layout`, transposing once (and caching) if needed."""
        t = self.tensors[index]
        if layout == "nchw" and len(t.shape) != 4:
            layout = "native"
        key = (index, layout)
        if key in self.values:
            return self.values[key]
        if t.const is not None:
            arr = t.const.astype(np.float32) if t.const.dtype == np.float16 else t.const
            if layout == "nchw":
                arr = arr.transpose(_NHWC_TO_NCHW)
            name = self._const(arr, t.name)
        else:
            have = self.layout.get(index)
            if have is None:
                raise UnsupportedModel(f"tensor {t.name!r} is used before it is produced")
            perm = _NHWC_TO_NCHW if layout == "nchw" else _NCHW_TO_NHWC
            name = self._node("Transpose", [self.values[(index, have)]], hint=t.name,
                              perm=list(perm))
        self.values[key] = name
        return name

    def _set(self, index: int, value: str, layout: str) -> None:
        if len(self.tensors[index].shape) != 4:
            layout = "native"
        self.values[(index, layout)] = value
        self.layout[index] = layout

    def _activation(self, value: str, code: int, hint: str) -> str:
        act = self.tfl.ActivationFunctionType
        if code == act.NONE:
            return value
        if code == act.RELU:
            return self._node("Relu", [value], hint=hint)
        if code == act.RELU6:
            return self._clip(value, 0.0, 6.0, hint)
        if code == act.RELU_N1_TO_1:
            return self._clip(value, -1.0, 1.0, hint)
        if code == act.TANH:
            return self._node("Tanh", [value], hint=hint)
        raise UnsupportedModel(f"fused activation {code} is not supported")

    def _clip(self, value: str, low: float, high: float, hint: str) -> str:
        lo = self._const(np.array(low, dtype=np.float32), f"{hint}_min")
        hi = self._const(np.array(high, dtype=np.float32), f"{hint}_max")
        return self._node("Clip", [value, lo, hi], hint=hint)

    def run(self):
        from onnx import TensorProto, helper

        graph_inputs, graph_outputs = [], []
        for k, index in enumerate(self._inputs()):
            t = self.tensors[index]
            if t.dtype != np.float32:
                raise UnsupportedModel(f"input {t.name!r} is {t.dtype}, expected float32")
            name = self.input_names[k] if self.input_names else t.name
            layout = "nchw" if self.input_layout == "nchw" and len(t.shape) == 4 else "native"
            shape = [t.shape[i] for i in _NHWC_TO_NCHW] if layout == "nchw" else list(t.shape)
            graph_inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shape))
            self.values[(index, layout)] = name
            self.layout[index] = layout

        handlers: dict[str, Callable] = {
            "CONV_2D": self._conv, "DEPTHWISE_CONV_2D": self._depthwise,
            "MAX_POOL_2D": self._max_pool, "AVERAGE_POOL_2D": self._avg_pool,
            "ADD": self._add, "MUL": self._mul, "PRELU": self._prelu, "PAD": self._pad,
            "RESHAPE": self._reshape, "CONCATENATION": self._concat,
            "RESIZE_BILINEAR": self._resize, "MEAN": self._mean,
            "FULLY_CONNECTED": self._fully_connected, "LOGISTIC": self._unary("Sigmoid"),
            "RELU": self._unary("Relu"), "TANH": self._unary("Tanh"),
            "RELU6": self._relu6, "DEQUANTIZE": self._dequantize,
        }
        for i in range(self.graph.OperatorsLength()):
            op = self.graph.Operators(i)
            code = self.model.OperatorCodes(op.OpcodeIndex())
            builtin = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())
            name = self.op_names.get(builtin, f"op{builtin}")
            if name == "CUSTOM":
                raise UnsupportedModel(f"custom operator {code.CustomCode()!r} is not supported")
            if name not in handlers:
                raise UnsupportedModel(f"operator {name} is not supported by this converter")
            ins = [op.Inputs(j) for j in range(op.InputsLength())]
            outs = [op.Outputs(j) for j in range(op.OutputsLength())]
            handlers[name](op, ins, outs)

        for k, index in enumerate(self._outputs()):
            t = self.tensors[index]
            name = self.output_names[k] if self.output_names else t.name
            value = self._get(index, "native")
            self._node("Identity", [value], [name], hint=name)
            graph_outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT,
                                                               list(t.shape)))
        if self.output_names and len(self.output_names) != len(graph_outputs):
            raise UnsupportedModel(f"{len(self.output_names)} output names given for "
                                   f"{len(graph_outputs)} outputs")

        graph = helper.make_graph(self.nodes, self.graph_name, graph_inputs, graph_outputs,
                                  initializer=self.initializers)
        model = helper.make_model(graph, producer_name="edge-agent tflite_to_onnx",
                                  producer_version=str(CONVERTER_VERSION),
                                  opset_imports=[helper.make_opsetid("", OPSET)])
        model.ir_version = 8  # onnxruntime ≥ 1.14 reads it; newer IRs add nothing we use
        model.doc_string = (f"converted from tflite sha256 "
                            f"{hashlib.sha256(self.data).hexdigest()} by edge-agent "
                            f"tflite_to_onnx v{CONVERTER_VERSION}")
        return model

    # -- operators -------------------------------------------------------------------------

    def _dequantize(self, op, ins, outs) -> None:
        src, dst = self.tensors[ins[0]], self.tensors[outs[0]]
        if src.const is not None:
            dst.const = src.const.astype(np.float32)
            return
        self._set(outs[0], self._node("Cast", [self._get(ins[0], "native")], hint=dst.name,
                                      to=1), "native")

    def _pads(self, padding: int, in_hw: tuple[int, int], kernel: tuple[int, int],
              strides: tuple[int, int], dilation: tuple[int, int]) -> list[int]:
        """ONNX pads [top, left, bottom, right] for TFLite SAME/VALID, as TFLite computes them."""
        if padding == self.tfl.Padding.VALID:
            return [0, 0, 0, 0]
        begin, end = [], []
        for size, k, s, d in zip(in_hw, kernel, strides, dilation):
            out = (size + s - 1) // s
            effective = (k - 1) * d + 1
            total = max((out - 1) * s + effective - size, 0)
            begin.append(total // 2)
            end.append(total - total // 2)
        return begin + end

    def _conv(self, op, ins, outs) -> None:
        o = self._options(op, "Conv2DOptions")
        w = self.tensors[ins[1]]
        if w.const is None:
            raise UnsupportedModel("CONV_2D with non-constant weights")
        weight = w.const.astype(np.float32).transpose(0, 3, 1, 2)  # OHWI → OIHW
        self._conv_node(o, ins, outs, weight, group=1)

    def _depthwise(self, op, ins, outs) -> None:
        o = self._options(op, "DepthwiseConv2DOptions")
        x, w = self.tensors[ins[0]], self.tensors[ins[1]]
        if w.const is None:
            raise UnsupportedModel("DEPTHWISE_CONV_2D with non-constant weights")
        in_channels, out_channels = x.shape[3], w.shape[3]
        multiplier = o.DepthMultiplier() or out_channels // in_channels
        if in_channels * multiplier != out_channels:
            raise UnsupportedModel(f"DEPTHWISE_CONV_2D {in_channels}→{out_channels} channels "
                                   f"with depth multiplier {multiplier}")
        # TFLite [1, kh, kw, C*M] with output channel c*M + m; ONNX grouped conv with group=C
        # expects [C*M, 1, kh, kw] ordered the same way.
        weight = w.const.astype(np.float32).transpose(3, 0, 1, 2)
        self._conv_node(o, ins, outs, weight, group=in_channels)

    def _conv_node(self, o, ins, outs, weight: np.ndarray, group: int) -> None:
        """One ONNX Conv (OIHW `weight`) for a TFLite conv's options, bias and activation."""
        x, w = self.tensors[ins[0]], self.tensors[ins[1]]
        kernel = weight.shape[2:]
        strides, dilation = (o.StrideH(), o.StrideW()), (o.DilationHFactor(), o.DilationWFactor())
        inputs = [self._get(ins[0], "nchw"), self._const(weight, w.name)]
        if len(ins) > 2 and ins[2] >= 0:
            inputs.append(self._get(ins[2], "native"))
        extra = {"group": group} if group != 1 else {}
        y = self._node("Conv", inputs, hint=self.tensors[outs[0]].name, **extra,
                       kernel_shape=list(kernel), strides=list(strides),
                       dilations=list(dilation),
                       pads=self._pads(o.Padding(), x.shape[1:3], kernel, strides, dilation))
        self._set(outs[0], self._activation(y, o.FusedActivationFunction(), "act"), "nchw")

    def _pool(self, op, ins, outs, op_type: str, **extra) -> None:
        o = self._options(op, "Pool2DOptions")
        x = self.tensors[ins[0]]
        kernel, strides = (o.FilterHeight(), o.FilterWidth()), (o.StrideH(), o.StrideW())
        y = self._node(op_type, [self._get(ins[0], "nchw")], hint=self.tensors[outs[0]].name,
                       kernel_shape=list(kernel), strides=list(strides),
                       pads=self._pads(o.Padding(), x.shape[1:3], kernel, strides, (1, 1)),
                       **extra)
        self._set(outs[0], self._activation(y, o.FusedActivationFunction(), "act"), "nchw")

    def _max_pool(self, op, ins, outs) -> None:
        self._pool(op, ins, outs, "MaxPool")

    def _avg_pool(self, op, ins, outs) -> None:
        # TFLite averages over the valid (unpadded) cells only.
        self._pool(op, ins, outs, "AveragePool", count_include_pad=0)

    def _binary_layout(self, ins) -> str:
        for i in ins:
            if not self._is_const(i) and self.layout.get(i) == "nchw":
                return "nchw"
        return "native"

    def _broadcast_const(self, index: int, layout: str, rank: int) -> str:
        """A constant operand, brought to the rank and layout of the other operand."""
        t = self.tensors[index]
        arr = t.const.astype(np.float32) if t.const.dtype == np.float16 else t.const
        arr = arr.reshape((1,) * (rank - arr.ndim) + arr.shape)
        if layout == "nchw":
            arr = arr.transpose(_NHWC_TO_NCHW)
        return self._const(arr, t.name)

    def _elementwise(self, op, ins, outs, op_type: str, options: str | None) -> None:
        layout = self._binary_layout(ins)
        rank = len(self.tensors[outs[0]].shape)
        values = [self._broadcast_const(i, layout, rank) if self._is_const(i)
                  else self._get(i, layout) for i in ins]
        y = self._node(op_type, values, hint=self.tensors[outs[0]].name)
        if options:
            y = self._activation(y, self._options(op, options).FusedActivationFunction(), "act")
        self._set(outs[0], y, layout)

    def _add(self, op, ins, outs) -> None:
        self._elementwise(op, ins, outs, "Add", "AddOptions")

    def _mul(self, op, ins, outs) -> None:
        self._elementwise(op, ins, outs, "Mul", "MulOptions")

    def _prelu(self, op, ins, outs) -> None:
        if not self._is_const(ins[1]):
            raise UnsupportedModel("PRELU with non-constant alpha")
        layout = self._binary_layout(ins[:1])
        rank = len(self.tensors[ins[0]].shape)
        name = self.tensors[outs[0]].name
        alpha = self.tensors[ins[1]].const.astype(np.float32)
        x = self._get(ins[0], layout)
        channels = self.tensors[ins[0]].shape[-1]
        if layout == "nchw" and alpha.size == channels:
            # onnxruntime's PRelu broadcasts slowly and breaks its blocked (NCHWc) layout: it
            # was 40% of the palm detector's time. The identity
            #   prelu(x) = a·x + (1 − a)·relu(x)
            # written as two per-channel 1×1 grouped convolutions and an Add (which ORT fuses
            # into the second convolution) is exact for any slope and stays blocked.
            a = alpha.reshape(channels, 1, 1, 1)
            ax = self._node("Conv", [x, self._const(a, f"{name}_alpha")], hint=name,
                            group=channels, kernel_shape=[1, 1])
            relu = self._node("Relu", [x], hint=name)
            rest = self._node("Conv", [relu, self._const(1.0 - a, f"{name}_1_minus_alpha")],
                              hint=name, group=channels, kernel_shape=[1, 1])
            self._set(outs[0], self._node("Add", [rest, ax], hint=name), layout)
            return
        slope = self._broadcast_const(ins[1], layout, rank)
        self._set(outs[0], self._node("PRelu", [x, slope], hint=name), layout)

    def _unary(self, op_type: str) -> Callable:
        def handler(op, ins, outs) -> None:
            layout = self.layout.get(ins[0], "native")
            self._set(outs[0], self._node(op_type, [self._get(ins[0], layout)],
                                          hint=self.tensors[outs[0]].name), layout)
        return handler

    def _relu6(self, op, ins, outs) -> None:
        layout = self.layout.get(ins[0], "native")
        self._set(outs[0], self._clip(self._get(ins[0], layout), 0.0, 6.0,
                                      self.tensors[outs[0]].name), layout)

    def _pad(self, op, ins, outs) -> None:
        if not self._is_const(ins[1]):
            raise UnsupportedModel("PAD with non-constant paddings")
        pads = self.tensors[ins[1]].const.astype(np.int64)  # [rank, 2] in NHWC order
        layout = self._binary_layout(ins[:1])
        if layout == "nchw" and pads.shape[0] == 4:
            pads = pads[list(_NHWC_TO_NCHW)]
        onnx_pads = self._const(np.concatenate([pads[:, 0], pads[:, 1]]), "pads")
        self._set(outs[0], self._node("Pad", [self._get(ins[0], layout), onnx_pads],
                                      hint=self.tensors[outs[0]].name, mode="constant"),
                  layout)

    def _reshape(self, op, ins, outs) -> None:
        shape = self._const(np.array(self.tensors[outs[0]].shape, dtype=np.int64), "shape")
        self._set(outs[0], self._node("Reshape", [self._get(ins[0], "native"), shape],
                                      hint=self.tensors[outs[0]].name), "native")

    def _concat(self, op, ins, outs) -> None:
        o = self._options(op, "ConcatenationOptions")
        rank = len(self.tensors[outs[0]].shape)
        axis = o.Axis() % rank
        layout = "nchw" if rank == 4 and all(
            self._is_const(i) or self.layout.get(i) == "nchw" for i in ins) else "native"
        if layout == "nchw":
            axis = _NHWC_TO_NCHW.index(axis)
        y = self._node("Concat", [self._get(i, layout) for i in ins],
                       hint=self.tensors[outs[0]].name, axis=axis)
        self._set(outs[0], self._activation(y, o.FusedActivationFunction(), "act"), layout)

    def _resize(self, op, ins, outs) -> None:
        o = self._options(op, "ResizeBilinearOptions")
        out = self.tensors[outs[0]].shape  # N, H, W, C
        if o is not None and o.AlignCorners():
            mode = "align_corners"
        elif o is not None and o.HalfPixelCenters():
            mode = "half_pixel"
        else:
            mode = "asymmetric"
        sizes = self._const(np.array([out[0], out[3], out[1], out[2]], dtype=np.int64), "sizes")
        y = self._node("Resize", [self._get(ins[0], "nchw"), "", "", sizes],
                       hint=self.tensors[outs[0]].name, mode="linear",
                       coordinate_transformation_mode=mode)
        self._set(outs[0], y, "nchw")

    def _mean(self, op, ins, outs) -> None:
        o = self._options(op, "ReducerOptions")
        keep = bool(o.KeepDims()) if o is not None else False
        x = self.tensors[ins[0]]
        rank = len(x.shape)
        axes = sorted(int(a) % rank for a in np.atleast_1d(self.tensors[ins[1]].const))
        layout = self.layout.get(ins[0], "native") if rank == 4 else "native"
        if layout == "nchw":
            nchw_axes = sorted(_NHWC_TO_NCHW.index(a) for a in axes)
            kept_nhwc = [a for a in range(4) if a not in axes]
            kept_nchw = [_NHWC_TO_NCHW[a] for a in range(4) if a not in nchw_axes]
            if keep or kept_nhwc == kept_nchw:
                axes = nchw_axes
            else:
                layout = "native"
        y = self._node("ReduceMean", [self._get(ins[0], layout)],
                       hint=self.tensors[outs[0]].name, axes=axes, keepdims=int(keep))
        self._set(outs[0], y, layout if keep else "native")

    def _fully_connected(self, op, ins, outs) -> None:
        o = self._options(op, "FullyConnectedOptions")
        w = self.tensors[ins[1]]
        if w.const is None:
            raise UnsupportedModel("FULLY_CONNECTED with non-constant weights")
        if o is not None and o.WeightsFormat() != 0:
            raise UnsupportedModel("FULLY_CONNECTED with shuffled weights")
        x = self._get(ins[0], "native")
        in_features = w.shape[1]
        if len(self.tensors[ins[0]].shape) != 2:
            x = self._node("Reshape", [x, self._const(np.array([-1, in_features], np.int64),
                                                      "flatten")], hint="flatten")
        inputs = [x, self._const(w.const.astype(np.float32), w.name)]
        if len(ins) > 2 and ins[2] >= 0:
            inputs.append(self._get(ins[2], "native"))
        y = self._node("Gemm", inputs, hint=self.tensors[outs[0]].name, transB=1)
        out_shape = self.tensors[outs[0]].shape
        if len(out_shape) != 2:
            y = self._node("Reshape", [y, self._const(np.array(out_shape, np.int64), "shape")])
        act = o.FusedActivationFunction() if o is not None else 0
        self._set(outs[0], self._activation(y, act, "act"), "native")
