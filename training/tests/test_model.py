"""The model against the published state_dict, its figures and hand-derived
cases. Run: training/.venv/bin/python -m unittest discover -s training/tests -t ."""

import re
import unittest
from pathlib import Path

import torch

from training.config import EDGE, PAPER
import numpy as np

from training.model import ISTNet, inference_parameters, rotation_from_6d
from training.prep import ball_query, farthest_point_sample, three_nn
from training.summary import example_inputs, flops_per_object

PUBLISHED = Path(__file__).with_name("paper_state_dict.txt")


def published_shapes():
    shapes = {}
    for line in PUBLISHED.read_text().splitlines():
        m = re.fullmatch(r"(\S+) \(([\d, ]*)\)", line.strip())
        assert m, line
        shapes[m.group(1)] = tuple(int(d) for d in m.group(2).replace(" ", "").split(",") if d)
    return shapes


class PaperConfig(unittest.TestCase):
    def test_state_dict_equals_the_published_one_name_for_name(self):
        want = published_shapes()
        got = {k: tuple(v.shape) for k, v in ISTNet(PAPER).state_dict().items()}
        self.assertEqual(len(want), 662)
        self.assertEqual(sorted(set(want) - set(got)), [], "missing")
        self.assertEqual(sorted(set(got) - set(want)), [], "extra")
        wrong = {k: (got[k], want[k]) for k in want if got[k] != want[k]}
        self.assertEqual(wrong, {})

    def test_value_counts_are_the_published_ones(self):
        # ISTNET.md: 21.8 M values in the inference part, 26.9 M in all.
        model = ISTNet(PAPER)
        total = sum(v.numel() for v in model.state_dict().values())
        self.assertEqual(round(inference_parameters(model) / 1e6, 1), 21.8)
        self.assertEqual(round(total / 1e6, 1), 26.9)

    def test_a_published_checkpoint_loads(self):
        # A checkpoint is a state_dict with the published names and shapes.
        donor = ISTNet(PAPER).state_dict()
        model = ISTNet(PAPER)
        model.load_state_dict({k: torch.randn_like(v.float()).to(v.dtype) if v.dim() else v
                               for k, v in donor.items()})


class Inference(unittest.TestCase):
    def check(self, cfg):
        model = ISTNet(cfg).eval()
        inputs = example_inputs(cfg, batch=2)
        with torch.no_grad():
            r, t, s, q = model(*inputs)
        self.assertEqual(tuple(r.shape), (2, 3, 3))
        self.assertEqual(tuple(t.shape), (2, 3))
        self.assertEqual(tuple(s.shape), (2, 3))
        self.assertEqual(tuple(q.shape), (2, cfg.n_points, 3))
        eye = torch.eye(3).expand(2, 3, 3)
        self.assertTrue(torch.allclose(r.transpose(1, 2) @ r, eye, atol=1e-5))
        self.assertTrue(torch.allclose(torch.linalg.det(r), torch.ones(2), atol=1e-5))
        return model, inputs

    def test_paper(self):
        self.check(PAPER)

    def test_edge_fits_the_cpu_budget(self):
        model, inputs = self.check(EDGE)
        self.assertLessEqual(flops_per_object(model, inputs), 1.5e9)

    def test_translation_follows_the_points(self):
        # The network centres the points and adds the centroid back: shifting
        # every point shifts the translation by the same amount.
        model = ISTNet(EDGE).eval()
        rgb, choose, points, category, idx = example_inputs(EDGE)
        shift = torch.tensor([0.1, -0.2, 0.3])
        with torch.no_grad():
            _, t0, _, _ = model(rgb, choose, points, category, idx)
            _, t1, _, _ = model(rgb, choose, points + shift, category, idx)
        self.assertTrue(torch.allclose(t1 - t0, shift.expand(1, 3), atol=1e-5))


class Geometry(unittest.TestCase):
    def test_rotation_from_6d_by_hand(self):
        # a = x axis, b = 2·y axis: R = I. a = (1, 1, 0), b = (0, 0, 3):
        # y = z-hat, z = (a × y)/|a × y| = (1, -1, 0)/√2, x = y × z.
        r = rotation_from_6d(torch.tensor([[1.0, 0, 0, 0, 2, 0], [1, 1, 0, 0, 0, 3]]))
        self.assertTrue(torch.allclose(r[0], torch.eye(3)))
        h = 2 ** -0.5
        want = torch.tensor([[h, 0, h], [h, 0, -h], [0, 1, 0.0]])
        self.assertTrue(torch.allclose(r[1], want, atol=1e-6))

    def test_farthest_point_sampling_on_a_line(self):
        # Points 0, 1, ..., 9 on x: start at 0, then 9, then 4 or 5 (4 is
        # the first at the largest distance).
        xyz = np.zeros((10, 3), np.float32)
        xyz[:, 0] = np.arange(10.0)
        self.assertEqual(farthest_point_sample(xyz, 3).tolist(), [0, 9, 4])

    def test_ball_query_takes_the_first_in_order_and_pads(self):
        xyz = np.array([[0.0, 0, 0], [5, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], np.float32)
        centre = np.zeros((1, 3), np.float32)
        self.assertEqual(ball_query(xyz, centre, 0.15, 4).tolist(), [[0, 2, 0, 0]])
        self.assertEqual(ball_query(xyz, centre, 1.0, 2).tolist(), [[0, 2]])

    def test_three_nn_weights(self):
        known = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [9, 9, 9]], np.float32)
        unknown = np.zeros((1, 3), np.float32)
        idx, w = three_nn(unknown, known)
        self.assertEqual(idx.tolist(), [[0, 1, 2]])
        # Distances 0, 1, 2: weights ∝ 1e8, 1, 0.5 -> almost all on point 0.
        self.assertAlmostEqual(float(w.sum()), 1.0, places=6)
        self.assertGreater(float(w[0, 0]), 0.999)


if __name__ == "__main__":
    unittest.main()
