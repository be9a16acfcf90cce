"""The tabletop regions' category classifier (docs/SEGMENTATION.md): a
small CNN on a region's crop (normalised RGB and the region's mask) with
its shape against the support plane, seven classes (the six categories and
`other`). Trained on `istnet dataset --regions` samples, exported to ONNX
for tract.

    python -m training.classifier train --data DIR --val DIR --out RUN
    python -m training.classifier report --checkpoint RUN/classifier.pt --data DIR
    python -m training.classifier export --checkpoint RUN/classifier.pt --out models

Inputs: `crop` (B, 4, 64, 64) float32 (RGB normalised with the ImageNet
statistics, then the mask, 0 or 1) and `geometry` (B, 8) float32
(`src/classify.rs` names them). Output: `scores` (B, 7), softmax
probabilities in CLASSES order.
"""

import argparse
import hashlib
import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import data
from .export import IMAGENET_MEAN, IMAGENET_STD, code_revision, write_vectors

CLASSES = ("bottle", "bowl", "camera", "can", "laptop", "mug", "other")
GEOMETRY = ("height_p95", "height_median", "footprint_major", "footprint_minor", "depth_median",
            "sqrt_area", "window_fill", "at_border")
CROP = 64


def conv(cin, cout, stride):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class RegionClassifier(nn.Module):
    """Four stages of two 3x3 convolutions (the first of each halves the
    size: 64 to 4), global average pooling; the geometry through batch
    norm and a layer of 32; both joined by a layer of 64 into 7 logits."""

    def __init__(self, widths=(16, 32, 64, 96)):
        super().__init__()
        layers, cin = [], 4
        for w in widths:
            layers += [conv(cin, w, 2), conv(w, w, 1)]
            cin = w
        self.features = nn.Sequential(*layers)
        self.geometry = nn.Sequential(nn.BatchNorm1d(len(GEOMETRY)), nn.Linear(len(GEOMETRY), 32),
                                      nn.ReLU(inplace=True))
        self.head = nn.Sequential(nn.Linear(cin + 32, 64), nn.ReLU(inplace=True),
                                  nn.Linear(64, len(CLASSES)))

    def forward(self, crop, geometry):
        f = self.features(crop).mean(dim=(2, 3))
        return self.head(torch.cat([f, self.geometry(geometry)], dim=1))


class Scores(nn.Module):
    """The exported graph: softmax probabilities."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, crop, geometry):
        return torch.softmax(self.model(crop, geometry), dim=1)


def crop_tensor(rgb, mask):
    """(B, 4, S, S) float32 from the dataset's u8 `rgb` (B, S, S, 3) and
    `mask` (B, S, S): the Rust side's `RegionPrep::write_crop`."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).float().div_(255.0).permute(0, 3, 1, 2)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    x = (x - mean) / std
    m = torch.from_numpy(np.ascontiguousarray(mask)).float().unsqueeze(1)
    return torch.cat([x, m], dim=1)


def load(directory):
    manifest, arrays = data.load(directory)
    if manifest.get("config") != "regions":
        raise data.DatasetError(f"{directory}: a {manifest.get('config')} dataset, not regions "
                                "(istnet dataset --regions)")
    return manifest, arrays


def jitter(rgb, rng):
    """Colour jitter per sample (brightness, contrast, saturation by up to
    20 %), on u8 RGB; returns float32 in 0..255."""
    x = rgb.astype(np.float32)
    b = len(x)
    gain = rng.uniform(0.8, 1.2, (b, 1, 1, 1)).astype(np.float32)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    contrast = rng.uniform(0.8, 1.2, (b, 1, 1, 1)).astype(np.float32)
    grey = x.mean(axis=3, keepdims=True)
    sat = rng.uniform(0.8, 1.2, (b, 1, 1, 1)).astype(np.float32)
    x = grey + (x - grey) * sat
    x = mean + (x - mean) * contrast
    return np.clip(x * gain, 0, 255)


def batches(arrays, batch, rng, train):
    n = len(arrays["label"])
    order = rng.permutation(n) if train else np.arange(n)
    for s in range(0, n, batch):
        i = np.sort(order[s:s + batch])
        rgb, mask = arrays["rgb"][i], arrays["mask"][i]
        if train:
            rgb = jitter(rgb, rng)
            flip = rng.random(len(i)) < 0.5
            rgb[flip] = rgb[flip, :, ::-1]
            mask = mask.copy()
            mask[flip] = mask[flip, :, ::-1]
        yield (crop_tensor(rgb, mask), torch.from_numpy(np.array(arrays["geometry"][i])),
               torch.from_numpy(np.array(arrays["label"][i]).astype(np.int64)))


def class_weights(labels):
    """Inverse square root of each class's frequency, mean 1."""
    counts = np.bincount(labels, minlength=len(CLASSES)).astype(np.float64)
    w = 1.0 / np.sqrt(np.maximum(counts, 1.0))
    return torch.tensor(w / w.mean(), dtype=torch.float32)


def evaluate(model, arrays, batch=256):
    """(accuracy, confusion matrix [true][predicted])."""
    model.eval()
    confusion = np.zeros((len(CLASSES), len(CLASSES)), dtype=np.int64)
    with torch.no_grad():
        for crop, geom, label in batches(arrays, batch, np.random.default_rng(0), train=False):
            pred = model(crop, geom).argmax(dim=1)
            for t, p in zip(label.tolist(), pred.tolist()):
                confusion[t, p] += 1
    return np.trace(confusion) / max(confusion.sum(), 1), confusion


def train(args):
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    manifest, arrays = load(args.data)
    _, val = load(args.val) if args.val else (None, None)
    model = RegionClassifier()
    steps = args.epochs * -(-len(arrays["label"]) // args.batch)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=steps)
    loss_fn = nn.CrossEntropyLoss(weight=class_weights(arrays["label"]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    history, start = [], time.time()
    for epoch in range(args.epochs):
        model.train()
        total, seen = 0.0, 0
        for crop, geom, label in batches(arrays, args.batch, rng, train=True):
            loss = loss_fn(model(crop, geom), label)
            opt.zero_grad()
            loss.backward()
            opt.step()
            schedule.step()
            total += loss.item() * len(label)
            seen += len(label)
        entry = {"epoch": epoch + 1, "loss": total / seen, "seconds": time.time() - start}
        if val is not None:
            entry["val_accuracy"] = float(evaluate(model, val)[0])
        history.append(entry)
        print(json.dumps(entry), flush=True)
    meta = {"data": str(Path(args.data).resolve()), "samples": len(arrays["label"]),
            "epochs": args.epochs, "batch": args.batch, "seed": args.seed,
            "source": manifest["source"], "wall_seconds": time.time() - start}
    torch.save({"model": model.state_dict(), "meta": meta, "history": history},
               out / "classifier.pt")
    return model


def load_checkpoint(path):
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = RegionClassifier()
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def report(args):
    """Accuracy per class and the confusion matrix, in Markdown."""
    model, _ = load_checkpoint(args.checkpoint)
    manifest, arrays = load(args.data)
    acc, cm = evaluate(model, arrays)
    lines = [f"{manifest['source']}: {cm.sum()} regions, accuracy {100 * acc:.1f} %", "",
             "| true \\ predicted | " + " | ".join(CLASSES) + " | recall |",
             "|---|" + "---:|" * (len(CLASSES) + 1)]
    for i, name in enumerate(CLASSES):
        recall = cm[i, i] / max(cm[i].sum(), 1)
        lines.append(f"| {name} | " + " | ".join(str(v) for v in cm[i]) + f" | {100 * recall:.1f} |")
    precision = [cm[i, i] / max(cm[:, i].sum(), 1) for i in range(len(CLASSES))]
    lines.append("| precision | " + " | ".join(f"{100 * p:.1f}" for p in precision) + " | |")
    text = "\n".join(lines)
    print(text)
    return acc, cm


def export(args):
    """OUT/istnet-classifier.onnx with metadata, and its vectors (the first
    samples of --data through PyTorch)."""
    model, ckpt = load_checkpoint(args.checkpoint)
    graph = Scores(model).eval()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "istnet-classifier.onnx"
    _, arrays = load(args.data)
    n = min(4, len(arrays["label"]))
    crop = crop_tensor(arrays["rgb"][:n], arrays["mask"][:n])
    geom = torch.from_numpy(np.array(arrays["geometry"][:n]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(graph, (crop, geom), str(path), input_names=["crop", "geometry"],
                          output_names=["scores"], opset_version=17, dynamo=False,
                          dynamic_axes={k: {0: "batch"} for k in ("crop", "geometry", "scores")})
    import onnx
    proto = onnx.load(str(path))
    meta = {"model": "region-classifier", "precision": "fp32", "crop": str(CROP), "n_points": "256",
            "classes": ",".join(CLASSES), "geometry": ",".join(GEOMETRY),
            "rgb_mean": ",".join(map(str, IMAGENET_MEAN)), "rgb_std": ",".join(map(str, IMAGENET_STD)),
            "code_revision": code_revision(), "checkpoint": Path(args.checkpoint).name,
            "checkpoint_sha256": hashlib.sha256(Path(args.checkpoint).read_bytes()).hexdigest()}
    for key in ("source", "samples", "epochs"):
        if key in ckpt.get("meta", {}):
            meta[f"training_{key}"] = str(ckpt["meta"][key])
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    onnx.save(proto, str(path))
    with torch.no_grad():
        scores = graph(crop, geom)
    write_vectors(out / "istnet-classifier.vectors", {"crop": crop, "geometry": geom},
                  {"scores": scores})
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--data", required=True, help="istnet dataset --regions output")
    t.add_argument("--val", help="a region dataset scored after each epoch")
    t.add_argument("--out", required=True)
    t.add_argument("--epochs", type=int, default=12)
    t.add_argument("--batch", type=int, default=128)
    t.add_argument("--lr", type=float, default=3e-3)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int)
    r = sub.add_parser("report")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--data", required=True)
    e = sub.add_parser("export")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--data", required=True, help="region samples for the test vectors")
    e.add_argument("--out", default="models")
    args = p.parse_args(argv)
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    {"train": train, "report": report, "export": export}[args.command](args)


if __name__ == "__main__":
    main()
