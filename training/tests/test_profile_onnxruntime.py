"""`training.profile_onnxruntime` reads ONNX Runtime's profile of an
exported graph: a time for the nodes ONNX Runtime ran, by operator."""

import tempfile
import unittest

import onnx

from training.export import export
from training.profile_onnxruntime import profile


class Profile(unittest.TestCase):
    def test_times_the_nodes_onnxruntime_runs(self):
        with tempfile.TemporaryDirectory() as tmp:
            path = export("edge", tmp)
            best = profile(path, runs=2)
            graph_ops = {n.op_type for n in onnx.load(str(path)).graph.node}
        ops = {op for _, op in best}
        # ONNX Runtime fuses some nodes (Conv and its activation into
        # FusedConv, NCHWc reorders): most operators are the graph's own.
        self.assertGreater(len(ops & graph_ops), 5, ops)
        self.assertIn("Gather", ops)
        self.assertTrue(all(time >= 0 for time in best.values()))
        self.assertGreater(sum(best.values()), 0)


if __name__ == "__main__":
    unittest.main()
