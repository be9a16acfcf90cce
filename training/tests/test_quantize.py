"""The int8 path: `training.quantize` writes a graph of standard ONNX
operators (tract has no contrib ops), in the recipe asked for, calibrated
on samples `istnet dataset` prepared, with metadata, and vectors whose
outputs ONNX Runtime computed from it.

Needs the `istnet` binary (target/release/istnet, or $ISTNET_BIN)."""

import json
import os
import subprocess
import tempfile
import unittest
from collections import Counter
from pathlib import Path

import numpy as np
import onnx

from training.export import export
from training.quantize import (MIN_CHANNELS, float_differences, output_steps, quantize,
                               shared_relus)
from training.tests.test_export import run_onnx

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("ISTNET_BIN", ROOT / "target/release/istnet"))


def calibration_set(out, *extra):
    """Four simulated frames' objects, unaugmented, as `istnet dataset`
    writes them."""
    subprocess.run([str(BIN), "dataset", "--from", "sim:3000", "--frames", "4", "--no-augment",
                    "--out", str(out), *extra], check=True, capture_output=True)
    return out


class Quantize(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.float_path = export("edge", cls.tmp.name)
        cls.calibration = calibration_set(Path(cls.tmp.name) / "calibration")
        cls.path, cls.differences = quantize(cls.float_path, cls.calibration, "fast")
        cls.model = onnx.load(str(cls.path))
        cls.chain_path, _ = quantize(cls.float_path, cls.calibration, "chain")
        cls.chain = onnx.load(str(cls.chain_path))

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
        self.assertRegex(recipe["calibration"], r"^minmax over \d+ objects of sim:seed=3000")

    def test_chain_recipe_keeps_the_shared_relus_float(self):
        # Every convolution int8; each PReLU's Relu (its input also feeds
        # the negative branch) on the dequantized convolution output.
        ops = Counter(n.op_type for n in self.chain.graph.node)
        self.assertEqual(ops["Conv"], 0)
        self.assertGreater(ops["QLinearConv"], 60)
        producers = {o: n.op_type for n in self.chain.graph.node for o in n.output}
        nodes = {n.name: n for n in self.chain.graph.node}
        shared = shared_relus(onnx.load(str(self.float_path)))
        self.assertEqual(len(shared), 4)  # the RGB extractor's PReLUs
        for name in shared:
            self.assertEqual(nodes[name].op_type, "Relu", name)
            self.assertEqual(producers[nodes[name].input[0]], "DequantizeLinear", name)

    def test_refuses_calibration_samples_of_another_configuration_or_augmented(self):
        paper = calibration_set(Path(self.tmp.name) / "paper", "--config", "paper")
        with self.assertRaisesRegex(SystemExit, "paper configuration"):
            quantize(self.float_path, paper, "fast")
        augmented = Path(self.tmp.name) / "augmented"
        subprocess.run([str(BIN), "dataset", "--from", "sim:3000", "--frames", "1",
                        "--out", str(augmented)], check=True, capture_output=True)
        with self.assertRaisesRegex(SystemExit, "no-augment"):
            quantize(self.float_path, augmented, "fast")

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
            quantize(self.path, self.calibration)
        with self.assertRaises(SystemExit):
            quantize(Path(self.tmp.name) / "missing.onnx", self.calibration)


if __name__ == "__main__":
    unittest.main()
