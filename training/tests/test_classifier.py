"""The region classifier: its inputs as the Rust side writes them, a few
epochs on the fixture's regions lower the loss, the export matches PyTorch
in ONNX Runtime, and a dataset of another kind is refused by name.

Needs the `istnet` binary (target/release/istnet, or $ISTNET_BIN).
"""

import os
import subprocess
import tempfile
import unittest
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from training import classifier
from training.data import DatasetError
from training.export import read_vectors

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("ISTNET_BIN", ROOT / "target/release/istnet"))
RECORDING = ROOT / "tests/fixtures/sim_test_8"


def regions(out):
    subprocess.run([str(BIN), "dataset", "--from", str(RECORDING), "--regions", "--out", str(out),
                    "--threads", "1"], check=True, capture_output=True)
    return out


class ClassifierTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.data = regions(Path(cls.tmp.name) / "regions")

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_samples_carry_labels_masks_and_geometry(self):
        manifest, arrays = classifier.load(self.data)
        n = manifest["samples"]
        self.assertGreater(n, 20)
        self.assertEqual(arrays["rgb"].shape, (n, 64, 64, 3))
        self.assertTrue(set(np.unique(arrays["mask"])) <= {0, 1})
        self.assertTrue(((arrays["label"] >= 0) & (arrays["label"] < 7)).all())
        # Every category of the fixture is some region's label, with the
        # IoU of the instance it is; table fragments are `other` at IoU 0.
        matched = arrays["iou"] >= 0.5
        self.assertTrue(set(range(6)) <= set(arrays["label"][matched].tolist()))
        self.assertTrue(((arrays["iou"] >= 0.5) | (arrays["iou"] == 0)).all())
        self.assertTrue((arrays["label"][~matched] == 6).all())
        g = arrays["geometry"]
        self.assertTrue(np.isfinite(g).all())
        self.assertTrue((g[:, 0] >= g[:, 1]).all(), "95th percentile height below the median")
        self.assertTrue((g[:, 2] >= g[:, 3]).all(), "major footprint axis below the minor")

    def test_epochs_lower_the_loss_and_the_export_matches(self):
        with tempfile.TemporaryDirectory() as tmp:
            run = Path(tmp) / "run"
            torch.set_num_threads(1)
            args = ["train", "--data", str(self.data), "--out", str(run), "--epochs", "8",
                    "--batch", "16", "--lr", "3e-3"]
            classifier.main(args)
            ckpt = torch.load(run / "classifier.pt", weights_only=False)
            losses = [h["loss"] for h in ckpt["history"]]
            self.assertLess(losses[-1], 0.7 * losses[0], losses)
            classifier.main(["export", "--checkpoint", str(run / "classifier.pt"),
                             "--data", str(self.data), "--out", tmp])
            inputs, outputs = read_vectors(Path(tmp) / "istnet-classifier.vectors")
            session = ort.InferenceSession(str(Path(tmp) / "istnet-classifier.onnx"))
            got = session.run(None, inputs)[0]
            np.testing.assert_allclose(got, outputs["scores"], atol=1e-5)
            np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=1e-5)

    def test_a_pose_dataset_is_refused(self):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([str(BIN), "dataset", "--from", str(RECORDING), "--out", tmp,
                            "--threads", "1"], check=True, capture_output=True)
            with self.assertRaisesRegex(DatasetError, "not regions"):
                classifier.load(tmp)


if __name__ == "__main__":
    unittest.main()
