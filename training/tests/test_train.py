"""Training: the loss terms against hand-computed cases, the samples of
`istnet dataset` against the numpy preparation, a few steps that lower the
loss, resuming bit for bit, two processes that end with the same weights,
and loading a checkpoint in the official repository's layout.

Needs the `istnet` binary (target/release/istnet, or $ISTNET_BIN): .ci/run
builds it before these tests."""

import json
import math
import os
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np
import torch

from training import prep
from training.config import EDGE, PAPER
from training.data import DatasetError, load
from training.losses import pose_distance, smooth_l1
from training.model import ConvBNReLU, ISTNet, first_layer_grouped, gather_points
from training.train import main as train_main, published_state_dict

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("ISTNET_BIN", ROOT / "target/release/istnet"))
RECORDING = ROOT / "tests/fixtures/sim_test_8"


def make_dataset(out, *extra):
    subprocess.run([str(BIN), "dataset", "--from", str(RECORDING), "--out", str(out),
                    "--shard-frames", "4", *extra], check=True, capture_output=True)


class Losses(unittest.TestCase):
    def test_pose_distance_by_hand(self):
        # R off by 90 degrees about z: columns x and y each differ by sqrt(2),
        # z by 0 -> mean 2 sqrt(2) / 3; t off by (3, 4, 0) -> 5; s by 1.
        r_gt = torch.eye(3)[None]
        r = torch.tensor([[[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]])
        d = pose_distance(r, torch.tensor([[3.0, 4, 0]]), torch.tensor([[1.0, 1, 2]]),
                          r_gt, torch.zeros(1, 3), torch.tensor([[1.0, 1, 1]]))
        self.assertAlmostEqual(float(d), 2 * math.sqrt(2) / 3 + 5 + 1, places=5)

    def test_smooth_l1_by_hand(self):
        # Differences 0.05 (quadratic: 0.05^2 / 0.2 = 0.0125) and 0.3
        # (linear: 0.3 - 0.05 = 0.25), summed over xyz, mean over points.
        p = torch.tensor([[[0.05, 0.3, 0.0], [0.0, 0.0, 0.0]]])
        d = smooth_l1(p, torch.zeros_like(p))
        self.assertAlmostEqual(float(d), (0.0125 + 0.25) / 2, places=6)

    def test_first_layer_grouped_equals_grouping_first(self):
        # In training mode too: BN's batch statistics see the same values.
        torch.manual_seed(5)
        layer = ConvBNReLU(3 + 8, 16).train()
        xyz, feats = torch.randn(2, 40, 3), torch.randn(2, 40, 8)
        centres = torch.randint(0, 40, (2, 10))
        new_xyz = gather_points(xyz, centres)
        g = torch.randint(0, 40, (2, 10, 6))
        grouped = torch.cat([gather_points(xyz, g) - new_xyz.unsqueeze(2), gather_points(feats, g)], -1)
        want = layer(grouped.permute(0, 3, 1, 2))
        got = first_layer_grouped(layer, xyz, feats, new_xyz, g)
        self.assertTrue(torch.allclose(got, want, atol=1e-5))


@unittest.skipUnless(BIN.is_file(), f"{BIN} not built")
class Samples(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.plain = Path(cls.tmp.name) / "plain"
        cls.augmented = Path(cls.tmp.name) / "augmented"
        make_dataset(cls.plain, "--no-augment")
        make_dataset(cls.augmented)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_samples_are_what_the_numpy_preparation_makes(self):
        manifest, a = load(self.plain)
        info = json.loads((RECORDING / "recording.json").read_text())["intrinsics"]
        k = (info["fx"], info["fy"], info["cx"], info["cy"])
        levels = prep.config_levels(EDGE)
        for i in range(manifest["samples"]):
            frame, inst = int(a["frame"][i]), int(a["instance"][i])
            rgb, depth, mask, meta = prep.read_frame(RECORDING, frame)
            seed = prep.derive(prep.derive(prep.derive(0, frame), 0xDA7A), inst)
            got = prep.prepare(rgb, depth, mask, inst, k, 512, 96, seed,
                               manifest["rgb_mean"], manifest["rgb_std"])
            np.testing.assert_array_equal(a["rgb"][i], got["crop_u8"])
            np.testing.assert_array_equal(a["choose"][i], got["choose"])
            np.testing.assert_array_equal(a["points"][i], got["points"])
            p = got["points"]
            idx = prep.pointnet_indices(levels, p - prep.centre(p))
            for level in range(4):
                np.testing.assert_array_equal(a[f"sa{level}_centroids"][i], idx["centroids"][level])
                np.testing.assert_array_equal(a[f"sa{level}_group1"][i], idx["groups"][level][1])
                np.testing.assert_allclose(a[f"fp{level}_nn_weight"][i], idx["nn_weight"][level],
                                           atol=1e-6)
            label = next(x for x in meta["instances"] if x["id"] == inst)
            r = np.array(label["rotation"])
            if a["symmetric"][i]:
                c, s = r[0, 0] + r[2, 2], r[0, 2] - r[2, 0]
                n = math.hypot(c, s)
                r = r @ np.array([[c / n, 0, -s / n], [0, 1, 0], [s / n, 0, c / n]])
            np.testing.assert_allclose(a["rotation"][i], r, atol=1e-6)
            size = np.array(label["size"])
            qo = (p - np.array(label["translation"])) @ r / np.linalg.norm(size)
            np.testing.assert_allclose(a["qo"][i], qo, atol=1e-5)

    def test_augmented_targets_stay_consistent(self):
        # Whatever moved the points moved the pose with them: Q_o from the
        # stored pose keeps inside a box of the stored size (plus jitter).
        manifest, a = load(self.augmented)
        self.assertEqual(manifest["augment"]["stretch"], [0.8, 1.2])
        for i in range(manifest["samples"]):
            r, t, s = a["rotation"][i], a["translation"][i], a["size"][i]
            self.assertLess(np.abs(r @ r.T - np.eye(3)).max(), 1e-5)
            self.assertAlmostEqual(float(np.linalg.det(r)), 1.0, places=5)
            local = (a["points"][i] - t) @ r
            self.assertTrue((np.abs(local) <= s / 2 + 0.012).all(), f"sample {i}")

    def test_a_truncated_shard_names_file_and_field(self):
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "ds"
            make_dataset(out, "--no-augment")
            f = out / "shard-00001" / "choose.npy"
            f.write_bytes(f.read_bytes()[:-10])
            with self.assertRaises(DatasetError) as e:
                load(out)
            self.assertIn("shard-00001", str(e.exception))
            self.assertIn("choose", str(e.exception))

    def train(self, out, iterations, *extra):
        train_main(["--data", str(self.augmented), "--out", str(out), "--iterations",
                    str(iterations), "--batch", "4", "--precision", "fp32", "--log-every", "1000",
                    "--checkpoint-every", "2", "--threads", "1", *extra])
        return torch.load(Path(out) / "last.pt", weights_only=False)

    def test_steps_lower_the_loss(self):
        with tempfile.TemporaryDirectory() as d:
            ckpt = self.train(Path(d), 30, "--max-samples", "8", "--log-every", "5")
            losses = [h["loss"] for h in ckpt["history"]]
            self.assertLess(losses[-1], 0.8 * losses[0], losses)

    def test_resume_continues_bit_for_bit(self):
        with tempfile.TemporaryDirectory() as d:
            whole = self.train(Path(d) / "whole", 6)
            self.train(Path(d) / "half", 6, "--stop-after", "4")
            part = self.train(Path(d) / "half", 6, "--resume", str(Path(d) / "half/last.pt"))
            for k, v in whole["model"].items():
                self.assertTrue(torch.equal(v, part["model"][k]), k)

    def test_two_processes_end_with_the_same_weights(self):
        with tempfile.TemporaryDirectory() as d:
            run = subprocess.run(
                [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                 "--master_port", "29517", "-m", "training.train", "--data", str(self.augmented),
                 "--out", d, "--iterations", "3", "--batch", "4", "--precision", "fp32",
                 "--threads", "1"], cwd=ROOT, capture_output=True, text=True)
            self.assertEqual(run.returncode, 0, run.stderr[-3000:])
            self.assertIn("weights identical on 2 ranks", run.stderr)


class ShippedModel(unittest.TestCase):
    def test_onnx_runtime_gives_the_vectors_outputs(self):
        import onnx
        import onnxruntime
        from training.export import read_vectors
        path = ROOT / "models/istnet-edge.onnx"
        meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        self.assertEqual(meta["weights"], "trained")
        inputs, outputs = read_vectors(path.with_suffix(".vectors"))
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        got = session.run(list(outputs), inputs)
        for (name, want), g in zip(outputs.items(), got):
            np.testing.assert_allclose(g, want, atol=1e-4, err_msg=name)

    def test_the_checkpoint_is_the_models_weights(self):
        import onnx
        path = ROOT / "models/istnet-edge.onnx"
        meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        ckpt = ROOT / "models/istnet-edge.pt"
        self.assertEqual(meta["checkpoint_sha256"],
                         __import__("hashlib").sha256(ckpt.read_bytes()).hexdigest())
        ISTNet(EDGE).load_state_dict(published_state_dict(ckpt), strict=True)


class Checkpoints(unittest.TestCase):
    def test_official_layout_loads_into_the_paper_config(self):
        torch.manual_seed(9)
        source = ISTNet(PAPER)
        state = {f"module.{k}": v for k, v in source.state_dict().items()}
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "epoch_30.pth"
            torch.save({"model": state, "optimizer": {}, "meta": {"epoch": 30}}, path)
            target = ISTNet(PAPER)
            target.load_state_dict(published_state_dict(path), strict=True)
        for k, v in source.state_dict().items():
            self.assertTrue(torch.equal(v, target.state_dict()[k]), k)


if __name__ == "__main__":
    unittest.main()
