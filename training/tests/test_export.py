"""The export: every rewritten layer (the export form) equals the original module, and
ONNX Runtime on the exported file gives PyTorch's outputs within 1e-4."""

import tempfile
import unittest
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch

from training.config import EDGE, PAPER
from training.export import export, read_vectors
from training.model import (ISTNet, PSPNet, SAModuleMSG, bilinear, gather_pixels,
                            gather_points, head_after_gather, max_over_neighbours,
                            mean_concat_mlp, parametric_relu)
from training.summary import example_inputs


class Rewrite(unittest.TestCase):
    def test_split_mean_concat_equals_the_original(self):
        torch.manual_seed(3)
        mlp = torch.nn.Sequential(torch.nn.Conv1d(64, 48, 1), torch.nn.ReLU(),
                                  torch.nn.Conv1d(48, 16, 1))
        x = torch.randn(2, 32, 100)
        a = mean_concat_mlp(mlp, x, export_form=False)
        b = mean_concat_mlp(mlp, x, export_form=True)
        self.assertTrue(torch.allclose(a, b, atol=1e-5))

    def test_bilinear_as_matrix_products_equals_interpolate(self):
        torch.manual_seed(4)
        # The PSP priors (align_corners=False, from 1, 2, 3, 6 bins, and a
        # size that is no multiple) and the x2 upsampling (align_corners=True).
        cases = [((1, 1), (12, 12), False), ((2, 2), (12, 12), False), ((3, 3), (12, 12), False),
                 ((6, 6), (12, 12), False), ((5, 7), (13, 9), False), ((12, 12), (24, 24), True),
                 ((48, 48), (96, 96), True), ((5, 7), (13, 9), True)]
        for (h, w), size, corners in cases:
            x = torch.randn(2, 3, h, w)
            a = bilinear(x, size, corners, export_form=False)
            b = bilinear(x, size, corners, export_form=True)
            self.assertEqual(a.shape, b.shape)
            self.assertLess((a - b).abs().max().item(), 1e-5, (h, w, size, corners))

    def test_parametric_relu_as_relu_and_clamp_equals_prelu(self):
        prelu = torch.nn.PReLU()
        with torch.no_grad():
            prelu.weight.fill_(-0.3)  # a negative slope too, not only the 0.25 default
        x = torch.randn(2, 4, 5, 5)
        x[0, 0, 0, 0] = 0.0
        self.assertTrue(torch.equal(parametric_relu(prelu, x, export_form=False),
                                    parametric_relu(prelu, x, export_form=True)))

    def test_max_pool_over_neighbours_equals_max(self):
        x = torch.randn(2, 8, 16, 32)
        self.assertTrue(torch.equal(max_over_neighbours(x, export_form=False),
                                    max_over_neighbours(x, export_form=True)))

    def test_head_after_gather_equals_head_then_gather(self):
        torch.manual_seed(6)
        psp = PSPNet(EDGE).eval()
        # BN statistics and a PReLU slope that are not the identity.
        bn, prelu = psp.final[1], psp.final[2]
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.5, 0.5)
        prelu.weight.data.fill_(0.2)
        s = 32
        rgb = torch.randn(2, 3, s, s)
        # Repeated pixels and the corners among them.
        choose = torch.randint(0, s * s, (2, 50))
        choose[0, :3] = torch.tensor([0, s * s - 1, 0])
        with torch.no_grad():
            a = gather_pixels(psp(rgb), choose)
            b = head_after_gather(psp, rgb, choose)
        self.assertEqual(a.shape, b.shape)
        self.assertLess((a - b).abs().max().item(), 1e-5)
        # Not vacuous: the head's output varies, some of it below zero.
        self.assertLess(a.min().item(), -0.01)

    def test_first_layer_before_grouping_equals_grouped_layer(self):
        torch.manual_seed(5)
        for cin in (0, 24):
            sa = SAModuleMSG(cin, ((16, 8), (12, 8))).eval()
            # Batch statistics and affine parameters that are not the identity.
            for m in sa.modules():
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.running_mean.uniform_(-0.5, 0.5)
                    m.running_var.uniform_(0.5, 2.0)
                    m.weight.data.uniform_(0.5, 1.5)
                    m.bias.data.uniform_(-0.5, 0.5)
            xyz = torch.randn(2, 40, 3)
            feats = torch.randn(2, 40, cin) if cin else None
            centroids = torch.randint(0, 40, (2, 10))
            groups = [torch.randint(0, 40, (2, 10, k)) for k in (4, 6)]
            with torch.no_grad():
                a = sa(xyz, feats, centroids, groups, export_form=False)
                b = sa(xyz, feats, centroids, groups, export_form=True)
            self.assertTrue(torch.equal(a[0], b[0]))
            self.assertEqual(a[1].shape, b[1].shape)
            self.assertLess((a[1] - b[1]).abs().max().item(), 1e-5, cin)
            # Not vacuous: the layers compute something, some of it clipped.
            self.assertGreater(a[1].abs().max().item(), 0.1)
            self.assertTrue(torch.equal(gather_points(xyz, centroids), a[0]))

    def test_whole_network_export_form_equals_original(self):
        for cfg in (EDGE, PAPER):
            model = ISTNet(cfg).eval()
            inputs = example_inputs(cfg, batch=2)
            with torch.no_grad():
                plain = model(*inputs)
                rewritten = model(*inputs, export_form=True)
            for p, s in zip(plain, rewritten):
                self.assertLess((p - s).abs().max().item(), 1e-4, cfg.name)


def run_onnx(path, vectors):
    """{output: (ONNX Runtime's value, the vectors' value)}."""
    inputs, want = read_vectors(vectors)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = dict(zip(want, session.run(list(want), inputs)))
    return {name: (got[name], want[name]) for name in want}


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
