"""`python -m training.export --config edge --out models/`: the inference
graph (no enhancers) as ONNX, with the rewrites tract needs, metadata
properties, and test vectors (inputs and PyTorch's outputs) for the Rust
side.

Inputs (B objects; docs/MODEL.md): `rgb` (B, 3, S, S) normalised crop,
`choose` (B, N) int64 pixel indices into it, `points` (B, N, 3) metres,
`category` (B,) int64, and the PointNet++ indices of the centred points:
per level l `sa{l}_centroids` (B, M_l), per scale s `sa{l}_group{s}`
(B, M_l, K_s), per propagation step i `fp{i}_nn_idx` (B, N_i, 3) int64 and
`fp{i}_nn_weight` (B, N_i, 3). Outputs: `rotation` (B, 3, 3), `translation`
(B, 3), `size` (B, 3), `nocs` (B, N, 3).
"""

import argparse
import hashlib
import json
import subprocess
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from .config import CONFIGS
from .model import ISTNet
from .summary import example_inputs
from .train import published_state_dict

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def index_names(cfg):
    names = []
    for level, sa in enumerate(cfg.sa):
        names.append(f"sa{level}_centroids")
        names += [f"sa{level}_group{s}" for s in range(len(sa.radii))]
    for i in range(len(cfg.fp)):
        names += [f"fp{i}_nn_idx", f"fp{i}_nn_weight"]
    return names


def flatten_indices(cfg, idx):
    flat = []
    for level in range(len(cfg.sa)):
        flat.append(idx["centroids"][level])
        flat += idx["groups"][level]
    for i in range(len(cfg.fp)):
        flat += [idx["nn_idx"][i], idx["nn_weight"][i]]
    return flat


class InferenceGraph(nn.Module):
    """ISTNet.forward with flat inputs, in the export form (`export_form`)."""

    def __init__(self, model: ISTNet):
        super().__init__()
        self.model = model
        self.cfg = model.cfg

    def forward(self, rgb, choose, points, category, *flat):
        cfg, it = self.cfg, iter(flat)
        idx = {"centroids": [], "groups": [], "nn_idx": [], "nn_weight": []}
        for sa in cfg.sa:
            idx["centroids"].append(next(it))
            idx["groups"].append([next(it) for _ in sa.radii])
        for _ in cfg.fp:
            idx["nn_idx"].append(next(it))
            idx["nn_weight"].append(next(it))
        return self.model(rgb, choose, points, category, idx, export_form=True)


def code_revision():
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True, cwd=Path(__file__).parent)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def checkpoint_metadata(path):
    """What the exported model says of its weights: the checkpoint's hash
    and, for this trainer's checkpoints, the training data and budget."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    meta = ckpt.get("meta", {}) if isinstance(ckpt, dict) else {}
    out = {"checkpoint": Path(path).name,
           "checkpoint_sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()}
    for key in ("data", "data_manifest", "samples", "terms", "batch"):
        if key in meta:
            out[f"training_{key}"] = str(meta[key])
    if isinstance(ckpt, dict) and "iteration" in ckpt:
        out["training_iterations"] = str(ckpt["iteration"])
    data = Path(meta.get("data", "")) / "manifest.json"
    if data.is_file():
        m = json.loads(data.read_text())
        out["training_source"] = (f"{m['source']}, {m['frames']} frames, split {m['split']}, "
                                  f"{m['samples']} samples, augmented: {m['augment'] is not None}")
    return out


def weights_only(checkpoint, out):
    """Writes the weights of a training checkpoint with its meta, iteration
    and loss history (what fine-tuning and the model card need) to `out`."""
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    slim = {k: ckpt[k] for k in ("model", "meta", "iteration", "history") if k in ckpt}
    torch.save(slim, out)
    return out


def export(cfg_name, out_dir, seed=0, batch=2, checkpoint=None):
    """Writes OUT/istnet-CFG.onnx and OUT/istnet-CFG.vectors/ (inputs and
    PyTorch outputs, raw little-endian, with a manifest). Weights are the
    checkpoint's (this trainer's or the official layout), or the seeded
    initialisation without one."""
    cfg = CONFIGS[cfg_name]
    torch.manual_seed(seed)
    model = ISTNet(cfg)
    if checkpoint:
        model.load_state_dict(published_state_dict(checkpoint))
    model.eval()
    graph = InferenceGraph(model).eval()
    rgb, choose, points, category, idx = example_inputs(cfg, batch=batch, seed=seed + 1)
    flat = flatten_indices(cfg, idx)
    inputs = ["rgb", "choose", "points", "category"] + index_names(cfg)
    outputs = ["rotation", "translation", "size", "nocs"]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"istnet-{cfg.name}.onnx"
    args = (rgb, choose, points, category, *flat)
    with warnings.catch_warnings():
        # Spatial sizes and neighbour counts become constants of the graph
        # (only the batch is dynamic), which is what the tracer warns of;
        # the deprecation is of this TorchScript-based exporter
        # (dynamo=False), the one the export and its tests are made with.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(graph, args, str(path), input_names=inputs, output_names=outputs,
                          opset_version=17, dynamo=False,
                          dynamic_axes={n: {0: "batch"} for n in inputs + outputs})
    proto = onnx.load(str(path))
    meta = {
        "config": cfg.name, "n_points": str(cfg.n_points), "crop": str(cfg.crop),
        "categories": "bottle,bowl,camera,can,laptop,mug",
        "rgb_mean": ",".join(map(str, IMAGENET_MEAN)), "rgb_std": ",".join(map(str, IMAGENET_STD)),
        "precision": "fp32", "code_revision": code_revision(),
        "pointnet": json.dumps([{"npoint": s.npoint, "radii": s.radii, "nsamples": s.nsamples}
                                for s in cfg.sa]),
        "weights": "trained" if checkpoint else f"random (seed {seed})",
    }
    if checkpoint:
        meta.update(checkpoint_metadata(checkpoint))
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    onnx.save(proto, str(path))
    with torch.no_grad():
        expected = model(rgb, choose, points, category, idx)
    write_vectors(out_dir / f"istnet-{cfg.name}.vectors",
                  dict(zip(inputs, args)), dict(zip(outputs, expected)))
    return path


def write_vectors(directory, inputs, outputs, steps=None):
    """NAME.bin (raw little-endian) per tensor and manifest.json listing
    inputs and outputs in graph order with dtype (f32, i64) and shape, and
    for outputs named in `steps` their quantization step. Tensors are
    PyTorch tensors or numpy arrays."""
    directory.mkdir(parents=True, exist_ok=True)
    steps = steps or {}
    manifest = {"inputs": [], "outputs": []}
    for kind, tensors in (("inputs", inputs), ("outputs", outputs)):
        for name, t in tensors.items():
            a = np.ascontiguousarray(t.detach().numpy() if torch.is_tensor(t) else t)
            dtype = {np.dtype(np.float32): "f32", np.dtype(np.int64): "i64"}[a.dtype]
            (directory / f"{name}.bin").write_bytes(a.tobytes())
            entry = {"name": name, "dtype": dtype, "shape": list(a.shape)}
            if kind == "outputs" and name in steps:
                entry["step"] = steps[name]
            manifest[kind].append(entry)
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")


def read_vectors(directory):
    """(inputs, outputs) of a vectors directory as dicts of numpy arrays in
    graph order: the inverse of `write_vectors`."""
    manifest = json.loads((directory / "manifest.json").read_text())
    dtypes = {"f32": np.float32, "i64": np.int64}

    def load(m):
        return np.fromfile(directory / f"{m['name']}.bin",
                           dtype=dtypes[m["dtype"]]).reshape(m["shape"])

    return ({m["name"]: load(m) for m in manifest["inputs"]},
            {m["name"]: load(m) for m in manifest["outputs"]})


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), action="append")
    parser.add_argument("--out", default="models")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", help="trained weights (training.train's, or the "
                        "official repository's checkpoint layout)")
    parser.add_argument("--weights-out", help="first write the checkpoint's weights alone "
                        "(with its meta and loss history, no optimiser) here, and export those")
    args = parser.parse_args()
    if args.weights_out:
        args.checkpoint = weights_only(args.checkpoint, args.weights_out)
    names = args.config or ([torch.load(args.checkpoint, map_location="cpu", weights_only=False)
                             .get("meta", {}).get("config", "edge")] if args.checkpoint
                            else sorted(CONFIGS))
    for name in names:
        print(export(name, args.out, args.seed, checkpoint=args.checkpoint))


if __name__ == "__main__":
    main()
