"""`python -m training.summary`: parameters and FLOPs per object of each
configuration (inference graph; FLOPs counted by PyTorch's FlopCounterMode,
a multiply-add = 2 FLOPs)."""

import torch
from torch.utils.flop_counter import FlopCounterMode

from .config import CONFIGS
from .model import ISTNet, inference_parameters
from .prep import batched_indices


def example_inputs(cfg, batch=1, seed=0):
    """Random inputs shaped like real ones: a normalised crop, pixel
    indices, points in a 20 cm ball 0.7 m in front of the camera."""
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randn(batch, 3, cfg.crop, cfg.crop, generator=g)
    choose = torch.randint(0, cfg.crop * cfg.crop, (batch, cfg.n_points), generator=g)
    points = torch.randn(batch, cfg.n_points, 3, generator=g) * 0.05
    points[..., 2] += 0.7
    category = torch.randint(0, cfg.n_categories, (batch,), generator=g)
    idx = batched_indices(cfg, points.numpy())
    return rgb, choose, points, category, idx


def flops_per_object(model, inputs):
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(*inputs)
    return counter.get_total_flops() / inputs[0].shape[0]


def main():
    for name, cfg in CONFIGS.items():
        model = ISTNet(cfg).eval()
        total = sum(v.numel() for v in model.state_dict().values())
        inference = inference_parameters(model)
        flops = flops_per_object(model, example_inputs(cfg))
        print(f"{name}: N={cfg.n_points} S={cfg.crop}: {inference / 1e6:.2f} M values in the "
              f"inference graph, {total / 1e6:.2f} M with the enhancers, "
              f"{flops / 1e9:.2f} GFLOP per object")


if __name__ == "__main__":
    main()
