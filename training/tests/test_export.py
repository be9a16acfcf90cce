"""The export: the rewritten (split) graph equals the original module, and
ONNX Runtime on the exported file gives PyTorch's outputs within 1e-4."""

import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch

from training.config import EDGE, PAPER
from training.export import export
from training.model import ISTNet, mean_concat_mlp
from training.summary import example_inputs


class Rewrite(unittest.TestCase):
    def test_split_mean_concat_layer_equals_the_original(self):
        torch.manual_seed(3)
        mlp = torch.nn.Sequential(torch.nn.Conv1d(64, 48, 1), torch.nn.ReLU(),
                                  torch.nn.Conv1d(48, 16, 1))
        x = torch.randn(2, 32, 100)
        a = mean_concat_mlp(mlp, x, split=False)
        b = mean_concat_mlp(mlp, x, split=True)
        self.assertTrue(torch.allclose(a, b, atol=1e-5))

    def test_whole_network_split_equals_original(self):
        for cfg in (EDGE, PAPER):
            model = ISTNet(cfg).eval()
            inputs = example_inputs(cfg, batch=2)
            with torch.no_grad():
                plain = model(*inputs)
                split = model(*inputs, split=True)
            for p, s in zip(plain, split):
                self.assertLess((p - s).abs().max().item(), 1e-4, cfg.name)


def run_onnx(path, vectors):
    manifest = json.loads((vectors / "manifest.json").read_text())
    dtypes = {"f32": np.float32, "i64": np.int64}

    def load(m):
        return np.fromfile(vectors / f"{m['name']}.bin", dtype=dtypes[m["dtype"]]).reshape(m["shape"])

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {m["name"]: load(m) for m in manifest["inputs"]}
    names = [m["name"] for m in manifest["outputs"]]
    got = dict(zip(names, session.run(names, feeds)))
    return {m["name"]: (got[m["name"]], load(m)) for m in manifest["outputs"]}


class Onnx(unittest.TestCase):
    def test_exported_edge_graph_matches_pytorch(self):
        with tempfile.TemporaryDirectory() as d:
            path = export("edge", d)
            meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
            self.assertEqual(meta["config"], "edge")
            self.assertEqual(int(meta["n_points"]), EDGE.n_points)
            self.assertEqual(int(meta["crop"]), EDGE.crop)
            for name, (got, want) in run_onnx(path, Path(d) / "istnet-edge.vectors").items():
                self.assertLess(np.abs(got - want).max(), 1e-4, name)


if __name__ == "__main__":
    unittest.main()
