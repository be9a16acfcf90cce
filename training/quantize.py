"""`python -m training.quantize MODEL.onnx --calibration DIR [--recipe NAME]
[--out DIR]`: the int8 form of an exported IST-Net graph (docs/MODEL.md,
"int8", records what each recipe costs and keeps).

Static post-training quantization with ONNX Runtime's quantizer,
calibrated on real activations: the per-object inputs of a dataset
`istnet dataset --no-augment` wrote (the runtime's own preparation,
src/prep.rs, on simulated or recorded frames), one object at a time.
Writes beside the model, or into --out, MODEL-int8.onnx (or
MODEL-RECIPE.onnx for the other recipes) with the float model's
metadata, `precision` = `int8`, the recipe and its calibration, and
MODEL-int8.vectors/: the float model's test inputs with ONNX Runtime's
outputs of the quantized graph, which tract is checked against.

Recipes (all QOperator format: QLinearConv and QLinearMatMul are standard
ONNX operators tract implements; uint8 activations, int8 weights):
  chain         every convolution, with everything that only moves values
                (ReLU folded in, max pool, gathers, reshapes) on uint8
                between them: the shipped int8 model
  fast          only the per-point 1x1 convolutions (Conv1d: the implicit
                transformation's and the estimators') of at least 192
                channels in and out whose input is no Concat (the edge
                graph's pose estimator's 256 to 256), per-tensor scales,
                and the operators that only move uint8 values between them
  all-conv      every convolution, per tensor, no pass-through operators
  per-channel   every convolution, per-channel weight scales
and, for the record of what was tried (docs/MODEL.md):
  qdq           every convolution in QDQ format (QuantizeLinear and
                DequantizeLinear around float operators)
  dynamic       every convolution as ConvInteger, activations quantized at
                run time (DynamicQuantizeLinear), no calibration
"""

import argparse
import json
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
from onnx import numpy_helper
from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                      QuantType, quant_pre_process, quantize_dynamic,
                                      quantize_static)

from .config import CONFIGS
from .data import DatasetError, load, to_batch
from .export import read_vectors, write_vectors

# Operators ONNX Runtime's quantizer rewrites to act on uint8 values
# without contrib operators (ReLU disappears into the preceding
# QLinearConv's output range).
MOVES_UINT8 = ["Relu", "MaxPool", "Gather", "Transpose", "Reshape", "Unsqueeze", "Squeeze"]
MIN_CHANNELS = 192

@dataclass(frozen=True)
class Recipe:
    """What to quantize, and how (module docstring)."""
    moves_uint8: bool = False       # ReLU, max pool, gathers, reshapes on uint8 too
    only_pointwise: bool = False    # only wide Conv1d 1x1 (excluded_convolutions)
    per_channel: bool = False
    qdq: bool = False               # QDQ format instead of QOperator
    int8_activations: bool = False  # int8 instead of uint8 activations
    dynamic: bool = False           # ConvInteger, activations quantized at run time

    def ops(self):
        return ["Conv"] + (MOVES_UINT8 if self.moves_uint8 else [])

    def describe(self, name, calibration):
        """The `quantization` metadata property."""
        if self.dynamic:
            activations, weights, calibration = "uint8, dynamic", "uint8 per-tensor", "none"
        else:
            activations = "int8" if self.int8_activations else "uint8"
            weights = "int8 per-channel" if self.per_channel else "int8 per-tensor"
        return {"recipe": name, "format": "QDQ" if self.qdq else "QOperator",
                "activations": activations, "weights": weights, "calibration": calibration}


DEFAULT_RECIPE = "chain"
RECIPES = {
    "fast": Recipe(moves_uint8=True, only_pointwise=True),
    "all-conv": Recipe(),
    "per-channel": Recipe(per_channel=True),
    "qdq": Recipe(qdq=True),
    "dynamic": Recipe(dynamic=True),
    "chain": Recipe(moves_uint8=True),
    "chain-s8": Recipe(moves_uint8=True, int8_activations=True),
    "fast-s8": Recipe(moves_uint8=True, only_pointwise=True, int8_activations=True),
}


class SkipIndexTensors(logging.Filter):
    """Drops the quantizer's warning for every int64 tensor (the PointNet++
    indices and their arithmetic) that a pass-through operator such as
    Gather touches: integers are not quantized, rightly."""

    def filter(self, record):
        text = record.getMessage()
        return not (text.startswith("Inference failed or unsupported type to quantize")
                    and "elem_type: 7\n" in text)


# Calibration methods (ONNX Runtime's): the range of each tensor from its
# extremes, or from a percentile of its values' magnitudes.
METHODS = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile}
ONNX_NUMPY = {onnx.TensorProto.FLOAT: np.float32, onnx.TensorProto.INT64: np.int64}


class Calibration(CalibrationDataReader):
    """The first `count` objects of a dataset, one at a time, as the
    graph's inputs (`inputs`: name to numpy type): the crop normalised as
    the runtime does, every index as the graph's integer type."""

    def __init__(self, manifest, arrays, inputs, count):
        # Only the graph's inputs: the samples' targets are not batched.
        self.manifest, self.inputs = manifest, inputs
        self.arrays = {name: arrays[name] for name in inputs}
        self.rows = iter(range(count))

    def get_next(self):
        row = next(self.rows, None)
        if row is None:
            return None
        batch = to_batch(self.manifest, self.arrays, [row])
        return {name: batch[name].numpy().astype(kind) for name, kind in self.inputs.items()}


def calibration_data(directory, model, cfg, count):
    """(manifest, arrays, inputs, objects) of the dataset `directory` for
    the float graph `model` of configuration `cfg`; SystemExit naming the
    dataset where it does not fit the graph."""
    try:
        manifest, arrays = load(directory)
    except DatasetError as e:
        raise SystemExit(f"--calibration: {e}") from e
    where = Path(directory) / "manifest.json"
    if manifest["config"] != cfg.name:
        raise SystemExit(f"{where}: samples of the {manifest['config']} configuration, "
                         f"the graph is {cfg.name} (istnet dataset --config {cfg.name})")
    if manifest.get("augment") is not None:
        raise SystemExit(f"{where}: augmented samples; calibrate on the points as measured "
                         "(istnet dataset --no-augment)")
    inputs = {}
    for i in model.graph.input:
        kind = ONNX_NUMPY.get(i.type.tensor_type.elem_type)
        if i.name not in arrays or kind is None:
            raise SystemExit(f"{where}: no field for the graph's input {i.name}")
        inputs[i.name] = kind
    objects = min(count, manifest["samples"])
    if objects == 0:
        raise SystemExit(f"{where}: no samples")
    return manifest, arrays, inputs, objects


def excluded_convolutions(model, recipe):
    """Names of the convolutions the recipe keeps in float: with
    `only_pointwise`, every kernel larger than 1 (tract quantizes those
    through an explicit im2col copy that costs more than the int8 product
    saves), every 2-D one (the ResNet's, the pyramid pooling's,
    PointNet++'s), every Conv1d of fewer than MIN_CHANNELS channels in or
    out, and every Conv1d of a Concat: on x86 the crate's float
    convolution runs those faster than tract's int8 product with its
    quantization, packing and requantization (the pyramid pooling's
    bottleneck 0.19 against 0.29 ms, layer4's 1x1 0.03 against 0.25, the
    main estimator's 128 to 256 on 512 points 0.27 against 0.34; on a
    Concat the float kernel reads the pieces in place where int8 quantizes
    and packs their concatenation: the pose estimator's 320 to 128 0.29
    against 0.36, the implicit transformation's 192 to 192 0.27 against
    0.30), where the int8 product wins on the widest of the 512 points
    (the pose estimator's 256 to 256: 0.39 against 0.46 ms)."""
    if not recipe.only_pointwise:
        return []
    weights = {w.name: list(w.dims) for w in model.graph.initializer}
    producers = {out: node.op_type for node in model.graph.node for out in node.output}
    keep = []
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        dims = weights.get(node.input[1])
        if (dims is None or len(dims) != 3 or any(k != 1 for k in dims[2:])
                or min(dims[0], dims[1]) < MIN_CHANNELS
                or producers.get(node.input[0]) == "Concat"):
            keep.append(node.name)
    return keep


def shared_relus(model):
    """Names of the Relu nodes whose input feeds other nodes too (the
    export form of PReLU: relu(x) + a * min(x, 0)). ONNX Runtime's
    quantizer folds a Relu into the preceding QLinearConv's output range
    and hands that one uint8 tensor to every consumer, so the other branch
    (min(x, 0)) would read clipped values, or, where the range keeps the
    negatives for it, the Relu would vanish (docs/MODEL.md, "int8", has
    what that did to the trained model's poses). These Relus stay float,
    on the dequantized convolution output."""
    consumers = {}
    for node in model.graph.node:
        for name in node.input:
            consumers[name] = consumers.get(name, 0) + 1
    return [n.name for n in model.graph.node
            if n.op_type == "Relu" and consumers.get(n.input[0], 0) > 1]


def quantize(src, calibration, recipe_name=DEFAULT_RECIPE, out_dir=None, objects=600,
             method="minmax"):
    """Writes the quantized graph of the float graph `src`, calibrated on
    the first `objects` samples of the dataset directory `calibration`,
    and its vectors; returns the graph's path and its outputs' largest
    differences from the float model's (`float_differences`)."""
    src = Path(src)
    recipe = RECIPES[recipe_name]
    if not src.is_file():
        raise SystemExit(f"{src}: no such file")
    try:
        float_model = onnx.load(str(src))
    except Exception as e:  # onnx raises protobuf's DecodeError and others
        raise SystemExit(f"{src}: not an ONNX file ({e})") from e
    meta = {p.key: p.value for p in float_model.metadata_props}
    if "config" not in meta or meta.get("precision") != "fp32":
        raise SystemExit(f"{src}: not a float graph written by training.export "
                         "(no config metadata, or precision is not fp32)")
    cfg = CONFIGS[meta["config"]]
    out_dir = Path(out_dir) if out_dir else src.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = "int8" if recipe_name == DEFAULT_RECIPE else recipe_name
    dst = out_dir / f"{src.stem}-{suffix}.onnx"
    skip = SkipIndexTensors()
    logging.getLogger().addFilter(skip)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            pre = Path(tmp) / "pre.onnx"
            # Constant folding and Conv + BatchNorm fusion before quantization.
            quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
            model = onnx.load(str(pre))
            manifest, arrays, inputs, objects = calibration_data(calibration, model, cfg, objects)
            calibrated = f"{method} over {objects} objects of {manifest['source']}"
            if recipe.dynamic:
                quantize_dynamic(str(pre), str(dst), op_types_to_quantize=recipe.ops(),
                                 weight_type=QuantType.QUInt8)
            else:
                fmt = QuantFormat.QDQ if recipe.qdq else QuantFormat.QOperator
                quantize_static(str(pre), str(dst), Calibration(manifest, arrays, inputs, objects),
                                quant_format=fmt, calibrate_method=METHODS[method],
                                op_types_to_quantize=recipe.ops(),
                                nodes_to_exclude=(excluded_convolutions(model, recipe)
                                                  + shared_relus(model)),
                                per_channel=recipe.per_channel,
                                activation_type=(QuantType.QInt8 if recipe.int8_activations
                                                 else QuantType.QUInt8),
                                weight_type=QuantType.QInt8)
    finally:
        logging.getLogger().removeFilter(skip)
    quantized = onnx.load(str(dst))
    # Shape inference's intermediate shapes name the batch differently
    # from the outputs; runtimes infer them again.
    del quantized.graph.value_info[:]
    del quantized.metadata_props[:]
    meta.update(precision="int8",
                quantization=json.dumps(recipe.describe(recipe_name, calibrated)))
    for k, v in meta.items():
        quantized.metadata_props.add(key=k, value=v)
    onnx.save(quantized, str(dst))
    differences = write_int8_vectors(dst, src.with_suffix(".vectors"), output_steps(quantized))
    return dst, differences


# Operators that select or move values without computing new ones.
MOVES = {"Transpose", "Gather", "GatherElements", "Reshape", "Squeeze", "Unsqueeze", "Slice",
         "Identity"}


def output_steps(model):
    """Per graph output whose values come straight from a dequantized
    tensor (through moves only), that tensor's quantization step: two
    runtimes may round a requantized value to neighbouring steps, so the
    Rust check allows two steps there."""
    producer = {o: n for n in model.graph.node for o in n.output}
    scales = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    steps = {}
    for out in model.graph.output:
        node = producer.get(out.name)
        while node is not None and node.op_type in MOVES:
            node = producer.get(node.input[0])
        if node is not None and node.op_type == "DequantizeLinear":
            scale = scales.get(node.input[1])
            if scale is not None and scale.size == 1:
                steps[out.name] = float(scale.reshape(()))
    return steps


def write_int8_vectors(model, float_vectors, steps):
    """MODEL.vectors/: the float vectors' inputs, ONNX Runtime's outputs,
    and each output's quantization `step` where there is one. Returns the
    outputs' largest differences from the float vectors' (`float_differences`)."""
    inputs, want = read_vectors(float_vectors)
    session = onnxruntime.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    names = list(want)
    outputs = dict(zip(names, session.run(names, inputs)))
    write_vectors(model.with_suffix(".vectors"), inputs, outputs, steps)
    return float_differences(outputs, want)


def float_differences(got, want):
    """How far the quantized graph's outputs are from the float model's
    (PyTorch's, from the float vectors): rotation in degrees, translation
    and size in millimetres, world coordinates in units of the object's
    normalised frame. With random weights this shows the recipe's rounding,
    not accuracy on real objects (that needs trained weights)."""
    # The angle of Ra^T Rb from the chord ||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2):
    # stable for small angles, where arccos of the trace is float32 noise.
    chord = np.linalg.norm((got["rotation"].astype(np.float64) - want["rotation"]), axis=(1, 2))
    angle = 2 * np.arcsin(np.clip(chord / (2 * np.sqrt(2)), 0, 1))
    return {
        "rotation_deg": float(np.degrees(angle).max()),
        "translation_mm": float(np.abs(got["translation"] - want["translation"]).max() * 1e3),
        "size_mm": float(np.abs(got["size"] - want["size"]).max() * 1e3),
        "nocs": float(np.abs(got["nocs"] - want["nocs"]).max()),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", nargs="+", help="float graphs from training.export")
    parser.add_argument("--calibration", required=True,
                        help="a dataset of the model's configuration (istnet dataset --no-augment)")
    parser.add_argument("--objects", type=int, default=600,
                        help="calibrate on the dataset's first N objects (default 600)")
    parser.add_argument("--method", choices=sorted(METHODS), default="minmax",
                        help="how a tensor's range is calibrated (default minmax)")
    parser.add_argument("--recipe", choices=sorted(RECIPES), action="append",
                        help=f"default: {DEFAULT_RECIPE} (repeat for several)")
    parser.add_argument("--out", help="directory (default: beside each model)")
    args = parser.parse_args()
    for src in args.model:
        for recipe in args.recipe or [DEFAULT_RECIPE]:
            path, differences = quantize(src, args.calibration, recipe, args.out, args.objects,
                                         args.method)
            print(path, "largest differences from the float model:",
                  ", ".join(f"{k} {v:.4g}" for k, v in differences.items()))


if __name__ == "__main__":
    main()
