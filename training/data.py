"""Training samples written by `istnet dataset` (docs/TRAINING.md): the
manifest, its `.npy` shards checked against it, and batches as tensors.

Everything that moves points (jitter, box stretch, rotation and
translation) and every PointNet++ index was computed by the Rust writer;
here only the colour jitter and the normalisation of the crop happen.
"""

import json
from pathlib import Path

import numpy as np
import torch

INDEX_FIELDS = ("centroids", "group", "nn_idx")


class DatasetError(Exception):
    """A manifest or shard that does not match; the message names the file
    and the field."""


def load(directory, max_samples=None):
    """(manifest, arrays): every field of every shard, concatenated in
    shard order, checked against the manifest's type and shape."""
    directory = Path(directory)
    path = directory / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: {e}") from e
    columns = {f["name"]: [] for f in manifest["fields"]}
    for shard in manifest["shards"]:
        for field in manifest["fields"]:
            file = directory / shard["dir"] / f"{field['name']}.npy"
            try:
                a = np.load(file, mmap_mode="r")
            except (OSError, ValueError) as e:
                raise DatasetError(f"{file}: field {field['name']}: {e}") from e
            want = (shard["samples"], *field["shape"])
            if a.dtype.str != field["dtype"] or a.shape != want:
                raise DatasetError(f"{file}: field {field['name']}: {a.dtype.str} {a.shape}, "
                                   f"the manifest says {field['dtype']} {want}")
            columns[field["name"]].append(a)
    arrays = {k: np.concatenate(v)[:max_samples] if v else np.zeros((0,)) for k, v in columns.items()}
    return manifest, arrays


def index_dict(cfg, batch, prefix=""):
    """The PointNet++ index inputs of `batch` (fields named as the
    manifest, optional `world_` prefix) in training.model's layout."""
    idx = {"centroids": [], "groups": [], "nn_idx": [], "nn_weight": []}
    for level, sa in enumerate(cfg.sa):
        idx["centroids"].append(batch[f"{prefix}sa{level}_centroids"])
        idx["groups"].append([batch[f"{prefix}sa{level}_group{s}"] for s in range(len(sa.radii))])
    for i in range(len(cfg.fp)):
        idx["nn_idx"].append(batch[f"{prefix}fp{i}_nn_idx"])
        idx["nn_weight"].append(batch[f"{prefix}fp{i}_nn_weight"])
    return idx


def colour_jitter(rgb, generator, strength=(0.2, 0.2, 0.2, 0.05)):
    """Per-sample brightness, contrast, saturation and hue jitter of
    (B, 3, S, S) values in [0, 1], as torchvision's ColorJitter ranges
    (hue as a rotation about the grey axis in YIQ space)."""
    b = rgb.shape[0]
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(b, 1, 1, 1, generator=generator)
    bri, con, sat, hue = strength
    x = rgb * u(1 - bri, 1 + bri)
    grey = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)
    x = grey.mean((2, 3), keepdim=True) + (x - grey.mean((2, 3), keepdim=True)) * u(1 - con, 1 + con)
    grey = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)
    x = grey + (x - grey) * u(1 - sat, 1 + sat)
    theta = (u(-hue, hue) * 2 * torch.pi).view(b)
    to_yiq = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    c, s = torch.cos(theta), torch.sin(theta)
    rot = torch.zeros(b, 3, 3)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = c, -s, s, c
    m = torch.linalg.inv(to_yiq) @ rot @ to_yiq
    x = torch.einsum("bij,bjhw->bihw", m, x)
    return x.clamp(0, 1)


def to_batch(manifest, arrays, rows, generator=None):
    """Tensors of the samples `rows`: the crop normalised (after colour
    jitter when a generator is given), indices as int64."""
    out = {}
    for name, a in arrays.items():
        v = torch.from_numpy(np.ascontiguousarray(a[rows]))
        if name == "rgb":
            v = v.permute(0, 3, 1, 2).float() / 255.0
            if generator is not None:
                v = colour_jitter(v, generator)
            mean = torch.tensor(manifest["rgb_mean"]).view(1, 3, 1, 1)
            std = torch.tensor(manifest["rgb_std"]).view(1, 3, 1, 1)
            v = ((v - mean) / std).contiguous()
        elif v.dtype in (torch.uint8, torch.int16, torch.uint16, torch.int32, torch.uint32):
            v = v.long()
        out[name] = v
    return out
