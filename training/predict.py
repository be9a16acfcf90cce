"""`python -m training.predict --checkpoint CKPT --recording DIR --out
results.jsonl`: PyTorch's poses for every object of a recording with a
category, from its ground-truth masks (score 1), in `istnet eval`'s JSON
lines, so a trained model is scored before and beside the Rust pipeline:

    istnet eval --gt DIR --results results.jsonl --iou legacy,exact

Inputs are prepared by `training.prep` (the numpy restatement of the Rust
preparation, seed `derive(derive(0, frame), instance)`).
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from . import prep
from .config import CONFIGS
from .model import ISTNet
from .train import published_state_dict

CATEGORIES = ("bottle", "bowl", "camera", "can", "laptop", "mug")


def load_model(checkpoint, config=None):
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    name = config or ckpt.get("meta", {}).get("config", "edge")
    model = ISTNet(CONFIGS[name])
    model.load_state_dict(published_state_dict(checkpoint))
    return model.eval()


def frame_objects(cfg, directory, frame, k):
    """(labels, inputs) of one frame's objects with a category and enough
    pixels."""
    rgb, depth, mask, meta = prep.read_frame(directory, frame)
    labels, inputs = [], []
    for inst in meta["instances"]:
        if inst.get("category") is None:
            continue
        got = prep.prepare(rgb, depth, mask, inst["id"], k, cfg.n_points, cfg.crop,
                           prep.derive(prep.derive(0, frame), inst["id"]),
                           prep.IMAGENET_MEAN, prep.IMAGENET_STD)
        if isinstance(got, str):
            continue
        labels.append(inst)
        inputs.append(got)
    return labels, inputs


@torch.no_grad()
def predict(model, labels, inputs):
    cfg = model.cfg
    points = np.stack([x["points"] for x in inputs])
    batch = (torch.from_numpy(np.stack([x["rgb"] for x in inputs])),
             torch.from_numpy(np.stack([x["choose"] for x in inputs])),
             torch.from_numpy(points),
             torch.tensor([CATEGORIES.index(label["category"]) for label in labels]),
             prep.batched_indices(cfg, points))
    r, t, s, _ = model(*batch)
    # The size head is unconstrained: an untrained or early model can give
    # an extent of zero or below, which no box has (and `istnet eval`
    # refuses). Sizes are clamped to 1 mm.
    s = s.clamp(min=1e-3)
    return [{"category": label["category"], "score": 1.0, "rotation": r[i].tolist(),
             "translation": t[i].tolist(), "size": s[i].tolist()}
            for i, label in enumerate(labels)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--recording", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--config", choices=sorted(CONFIGS))
    p.add_argument("--frames", type=int, help="the first N frames only")
    args = p.parse_args(argv)
    model = load_model(args.checkpoint, args.config)
    info = json.loads((Path(args.recording) / "recording.json").read_text())
    k = info["intrinsics"]
    k = (k["fx"], k["fy"], k["cx"], k["cy"])
    frames = info["frames"] if args.frames is None else min(args.frames, info["frames"])
    with open(args.out, "w") as out:
        for frame in range(frames):
            labels, inputs = frame_objects(model.cfg, args.recording, frame, k)
            preds = predict(model, labels, inputs) if inputs else []
            out.write(json.dumps({"image": frame, "predictions": preds}) + "\n")


if __name__ == "__main__":
    main()
