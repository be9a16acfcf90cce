"""`python -m training.curves CKPT --out curves.png`: the loss history a
checkpoint of `training.train` carries, drawn as a PNG (each term on a
log scale against the iteration), for the model card."""

import argparse
import math

import torch
from PIL import Image, ImageDraw

COLOURS = {"loss": (0, 0, 0), "main": (214, 39, 40), "cam": (31, 119, 180),
           "world": (44, 160, 44), "qo": (148, 103, 189), "feature": (255, 127, 14)}


def draw(history, path, width=900, height=500):
    img = Image.new("RGB", (width, height), "white")
    g = ImageDraw.Draw(img)
    left, right, top, bottom = 70, width - 130, 20, height - 50
    its = [h["iteration"] for h in history]
    values = [h[k] for h in history for k in COLOURS if k in h and h[k] > 0]
    lo, hi = math.log10(min(values)), math.log10(max(values))
    x = lambda i: left + (right - left) * (i - its[0]) / max(1, its[-1] - its[0])
    y = lambda v: bottom - (bottom - top) * (math.log10(v) - lo) / max(1e-9, hi - lo)
    g.rectangle([left, top, right, bottom], outline=(120, 120, 120))
    for e in range(math.floor(lo), math.ceil(hi) + 1):
        for m in (1, 2, 5):
            v = m * 10 ** e
            if 10 ** lo <= v <= 10 ** hi:
                g.line([left, y(v), right, y(v)], fill=(230, 230, 230))
                g.text((8, y(v) - 6), f"{v:g}", fill=(60, 60, 60))
    for k in range(5):
        i = its[0] + (its[-1] - its[0]) * k / 4
        g.text((x(i) - 15, bottom + 8), f"{int(i)}", fill=(60, 60, 60))
    g.text(((left + right) // 2 - 30, height - 22), "iteration", fill=(0, 0, 0))
    for n, (key, colour) in enumerate(COLOURS.items()):
        points = [(x(h["iteration"]), y(h[key])) for h in history if h.get(key, 0) > 0]
        if len(points) > 1:
            g.line(points, fill=colour, width=2 if key == "loss" else 1)
            g.text((right + 12, top + 18 * n), key + (" (smoothed)" if key == "loss" else ""),
                   fill=colour)
    img.save(path)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    draw(ckpt["history"], args.out)


if __name__ == "__main__":
    main()
