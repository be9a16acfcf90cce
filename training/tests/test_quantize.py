"""The int8 path: `training.quantize` writes a graph of standard ONNX
operators (tract has no contrib ops), in the recipe asked for, with
metadata, and vectors whose outputs ONNX Runtime computed from it."""

import json
import tempfile
import unittest
from collections import Counter
from pathlib import Path

import numpy as np
import onnx

from training.export import export
from training.quantize import MIN_CHANNELS, float_differences, output_steps, quantize
from training.tests.test_export import run_onnx


class Quantize(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.float_path = export("edge", cls.tmp.name)
        cls.path, cls.differences = quantize(cls.float_path, "fast")
        cls.model = onnx.load(str(cls.path))

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_only_standard_operators(self):
        domains = {n.domain for n in self.model.graph.node}
        self.assertLessEqual(domains, {"", "ai.onnx"})

    def test_fast_recipe_quantizes_the_widest_per_point_convolutions_only(self):
        weights = {w.name: list(w.dims) for w in self.model.graph.initializer}
        producers = {out: n.op_type for n in self.model.graph.node for out in n.output}
        quantized = [n for n in self.model.graph.node if n.op_type == "QLinearConv"]
        # The pose estimator's 256 to 256; not its 320 to 128 nor the
        # implicit transformation's 192 to 192, both of a Concat.
        self.assertGreaterEqual(len(quantized), 1)
        for n in quantized:
            dims = weights[n.input[3]]  # x, x_scale, x_zero_point, w, ...
            self.assertEqual(dims[2:], [1], n.name)
            self.assertGreaterEqual(min(dims[:2]), MIN_CHANNELS, n.name)
        float_convs = [(weights[n.input[1]], producers.get(n.input[0]))
                       for n in self.model.graph.node if n.op_type == "Conv"]
        self.assertTrue(any(dims[2:] == [3, 3] for dims, _ in float_convs))
        self.assertTrue(any(dims[2:] == [1, 1] and min(dims[:2]) >= MIN_CHANNELS
                            for dims, _ in float_convs))
        self.assertTrue(any(dims[2:] == [1] and min(dims[:2]) >= MIN_CHANNELS
                            and source == "Concat" for dims, source in float_convs))
        self.assertFalse(any(dims[2:] == [1] and min(dims[:2]) >= MIN_CHANNELS
                             and source != "Concat" for dims, source in float_convs))

    def test_metadata(self):
        meta = {p.key: p.value for p in self.model.metadata_props}
        self.assertEqual(meta["precision"], "int8")
        self.assertEqual(meta["config"], "edge")
        recipe = json.loads(meta["quantization"])
        self.assertEqual(recipe["recipe"], "fast")
        self.assertEqual(recipe["weights"], "int8 per-tensor")

    def test_vectors_are_onnx_runtime_on_the_quantized_graph(self):
        vectors = self.path.with_suffix(".vectors")
        for name, (got, want) in run_onnx(self.path, vectors).items():
            self.assertLess(np.abs(got - want).max(), 1e-6, name)
        manifest = json.loads((vectors / "manifest.json").read_text())
        steps = {m["name"]: m.get("step") for m in manifest["outputs"]}
        # The recipe's last quantized layers feed float ones: no output
        # comes from a dequantized tensor.
        self.assertEqual(steps, {"rotation": None, "translation": None, "size": None,
                                 "nocs": None})

    def test_output_steps_by_hand(self):
        # a: uint8 values dequantized at a step of 0.5, then transposed;
        # b: a float ReLU; c: dequantized with a scale per channel.
        h = onnx.helper
        graph = h.make_graph(
            [h.make_node("DequantizeLinear", ["x", "half", "zero"], ["dx"]),
             h.make_node("Transpose", ["dx"], ["a"]),
             h.make_node("Relu", ["y"], ["b"]),
             h.make_node("DequantizeLinear", ["x", "scales", "zeros"], ["c"], axis=1)],
            "steps",
            [h.make_tensor_value_info("x", onnx.TensorProto.UINT8, [2, 2]),
             h.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [2])],
            [h.make_tensor_value_info(n, onnx.TensorProto.FLOAT, None) for n in "abc"],
            [h.make_tensor("half", onnx.TensorProto.FLOAT, [], [0.5]),
             h.make_tensor("zero", onnx.TensorProto.UINT8, [], [0]),
             h.make_tensor("scales", onnx.TensorProto.FLOAT, [2], [0.5, 0.25]),
             h.make_tensor("zeros", onnx.TensorProto.UINT8, [2], [0, 0])])
        self.assertEqual(output_steps(h.make_model(graph)), {"a": 0.5})

    def test_close_to_the_float_model(self):
        # Random weights: a bound on the recipe's rounding, not accuracy.
        self.assertLess(self.differences["rotation_deg"], 1.0)
        self.assertLess(self.differences["translation_mm"], 1.0)
        self.assertLess(self.differences["size_mm"], 1.0)
        self.assertLess(self.differences["nocs"], 0.01)

    def test_float_differences_by_hand(self):
        # A 0.01-degree turn about z against the identity: below what the
        # arccos of the trace resolves in float32, the chord form gets it.
        a = np.radians(0.01)
        turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]],
                        dtype=np.float32)
        zeros = np.zeros((1, 3), np.float32)
        got = {"rotation": turn[None], "translation": zeros + 0.002, "size": zeros,
               "nocs": np.full((1, 4, 3), 0.5, np.float32)}
        want = {"rotation": np.eye(3, dtype=np.float32)[None], "translation": zeros,
                "size": zeros - 0.001, "nocs": np.full((1, 4, 3), 0.25, np.float32)}
        d = float_differences(got, want)
        self.assertAlmostEqual(d["rotation_deg"], 0.01, delta=1e-4)
        self.assertAlmostEqual(d["translation_mm"], 2.0, places=4)
        self.assertAlmostEqual(d["size_mm"], 1.0, places=4)
        self.assertAlmostEqual(d["nocs"], 0.25, places=6)

    def test_refuses_a_graph_that_is_not_a_float_export(self):
        with self.assertRaises(SystemExit):
            quantize(self.path)
        with self.assertRaises(SystemExit):
            quantize(Path(self.tmp.name) / "missing.onnx")


if __name__ == "__main__":
    unittest.main()
