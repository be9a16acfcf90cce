"""Model configurations: `paper` (the published sizes, state_dict equal to
../shared/design/paper_state_dict.txt) and `edge` (the same design, fewer
points, a smaller crop and narrower layers, for robot CPUs)."""

from dataclasses import dataclass


@dataclass(frozen=True)
class SetAbstraction:
    """One PointNet++ MSG level: `npoint` centroids, one ball query per
    (radius, nsample), a shared MLP per scale (output widths)."""
    npoint: int
    radii: tuple
    nsamples: tuple
    mlps: tuple


@dataclass(frozen=True)
class Config:
    name: str
    n_points: int
    crop: int
    # RGB extractor: ResNet-18 stage widths, PSP bin sizes, PSP output,
    # upsampling block widths, per-pixel feature width.
    resnet_widths: tuple = (64, 128, 256, 512)
    psp_bins: tuple = (1, 2, 3, 6)
    psp_out: int = 1024
    up_widths: tuple = (256, 64, 64)
    rgb_feat: int = 128
    # Point extractor.
    sa: tuple = ()
    # Feature propagation widths, finest level first (FP_modules[0] makes
    # the per-point features F_P).
    fp: tuple = ()
    # Position encoding widths (3 -> pe[0] -> pe[1]).
    pe: tuple = (32, 64)
    # Implicit space transformation.
    ist_local: tuple = (384, 256)
    ist_world: tuple = (384, 256, 128)
    nocs_head: tuple = (256, 128)
    # Pose estimators: per-point MLP, after concatenating the mean, heads.
    pose_mlp1: tuple = (256, 256)
    pose_mlp2: tuple = (512, 512)
    head: tuple = (512, 256)
    # World-space enhancer's point extractor radii (training only).
    world_radii: tuple = ((0.05, 0.10), (0.10, 0.20), (0.20, 0.30), (0.30, 0.40))
    n_categories: int = 6


def _sa(npoints, radii, nsamples, mlps):
    return tuple(SetAbstraction(n, r, nsamples, m) for n, r, m in zip(npoints, radii, mlps))


PAPER = Config(
    name="paper",
    n_points=1024,
    crop=192,
    sa=_sa(
        (512, 256, 128, 64),
        ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16)),
        (16, 32),
        (
            ((16, 16, 32), (16, 16, 32)),
            ((32, 32, 64), (32, 32, 64)),
            ((64, 64, 128), (64, 64, 128)),
            ((128, 128, 256), (128, 128, 256)),
        ),
    ),
    fp=((128, 128), (256, 256), (256, 256), (512, 512)),
)

EDGE = Config(
    name="edge",
    n_points=512,
    crop=96,
    resnet_widths=(32, 64, 96, 128),
    psp_out=128,
    up_widths=(64, 32, 32),
    rgb_feat=64,
    sa=_sa(
        (256, 128, 64, 32),
        ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16)),
        (16, 32),
        (
            ((16, 16, 32), (16, 16, 32)),
            ((32, 32, 64), (32, 32, 64)),
            ((48, 48, 96), (48, 48, 96)),
            ((64, 64, 128), (64, 64, 128)),
        ),
    ),
    fp=((64, 64), (128, 128), (128, 128), (256, 256)),
    pe=(32, 64),
    ist_local=(192, 128),
    ist_world=(192, 128, 64),
    nocs_head=(128, 64),
    pose_mlp1=(128, 128),
    pose_mlp2=(256, 256),
    head=(256, 128),
)

CONFIGS = {c.name: c for c in (PAPER, EDGE)}
