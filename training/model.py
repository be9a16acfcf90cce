"""IST-Net (Liu et al., ICCV 2023) in PyTorch, as ../shared/design/ISTNET.md
describes it: RGB extractor (PSPNet on a dilated ResNet-18), point extractor
(PointNet++ MSG), position encodings, the implicit space transformation with
its world-coordinate head, the main pose estimator, and the training-only
camera-space and world-space enhancers.

Module names follow the published model, so that the `paper` configuration's
state_dict equals ../shared/design/paper_state_dict.txt name for name and
shape for shape and `load_state_dict` takes a published checkpoint.

PointNet++ sampling and grouping (farthest point sampling, ball query, three
nearest neighbours) are not part of the network: the Rust preparation
(src/prep.rs, restated in numpy in `training.prep`) computes them from the
points, and the network takes them as inputs, so that an exported graph
needs no custom operators (docs/MODEL.md).
"""

import torch
from torch import nn
from torch.nn import functional as F

from .config import Config


# ------------------------------------------------- export rewrites ----
# Each takes `export_form`: False computes the layer as the published model
# does, True as the ONNX export does; both are the same function
# (training/tests/test_export.py), the second a graph tract runs faster.

def interpolation_matrix(n_in, n_out, align_corners):
    """(n_out, n_in): 1-D linear interpolation with PyTorch's source
    coordinates for `bilinear` resizing."""
    i = torch.arange(n_out, dtype=torch.float32)
    if align_corners:
        src = i * ((n_in - 1) / (n_out - 1) if n_out > 1 else 0.0)
    else:
        src = ((i + 0.5) * (n_in / n_out) - 0.5).clamp(min=0)
    i0 = src.floor().long().clamp(max=n_in - 1)
    i1 = (i0 + 1).clamp(max=n_in - 1)
    frac = src - i0
    a = torch.zeros(n_out, n_in)
    rows = torch.arange(n_out)
    a.index_put_((rows, i0), 1 - frac, accumulate=True)
    a.index_put_((rows, i1), frac, accumulate=True)
    return a


def bilinear(x, size, align_corners, export_form):
    """Bilinear resizing of B, C, H, W to `size`. Export form: A_h · x · A_w^T
    with constant interpolation matrices, two matrix products instead of a
    Resize (tract's is a slow per-element loop)."""
    h, w = (int(v) for v in size)
    if not export_form:
        return F.interpolate(x, size=(h, w), mode="bilinear", align_corners=align_corners)
    a_h = interpolation_matrix(int(x.shape[2]), h, align_corners)
    a_w = interpolation_matrix(int(x.shape[3]), w, align_corners)
    return a_h @ x @ a_w.t()


def parametric_relu(prelu, x, export_form):
    """`prelu(x)`. Export form: relu(x) + a · min(x, 0), element-wise
    operators tract fuses, instead of PRelu (a comparison and a select)."""
    if not export_form:
        return prelu(x)
    return F.relu(x) + prelu.weight * x.clamp(max=0)


def max_over_neighbours(x, export_form):
    """Max over the last axis (the K grouped neighbours) of B, C, M, K.
    Export form: a (1, K) max pool; tract's ReduceMax slices per output."""
    if not export_form:
        return x.max(dim=3).values
    return F.max_pool2d(x, (1, int(x.shape[3])))[..., 0]


# ---------------------------------------------------------------- RGB ----

class BasicBlock(nn.Module):
    def __init__(self, inplanes, planes, stride=1, dilation=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, dilation, dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, dilation, dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        skip = x if self.downsample is None else self.downsample(x)
        return F.relu(out + skip)


class DilatedResNet18(nn.Module):
    """ResNet-18 with layer3 dilated 2 and layer4 dilated 4, both stride 1:
    output stride 8. `fc` is kept (unused) for the published state_dict."""

    def __init__(self, widths):
        super().__init__()
        w0 = widths[0]
        self.conv1 = nn.Conv2d(3, w0, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w0)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.inplanes = w0
        self.layer1 = self._layer(widths[0], 1, 1)
        self.layer2 = self._layer(widths[1], 2, 1)
        self.layer3 = self._layer(widths[2], 1, 2)
        self.layer4 = self._layer(widths[3], 1, 4)
        self.fc = nn.Linear(widths[3], 1000)

    def _layer(self, planes, stride, dilation):
        downsample = None
        if stride != 1 or self.inplanes != planes:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))
        blocks = [BasicBlock(self.inplanes, planes, stride, dilation, downsample),
                  BasicBlock(planes, planes, 1, dilation)]
        self.inplanes = planes
        return nn.Sequential(*blocks)

    def forward(self, x):
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class PSPModule(nn.Module):
    def __init__(self, channels, out, bins):
        super().__init__()
        self.stages = nn.ModuleList(
            nn.Sequential(nn.AdaptiveAvgPool2d(b), nn.Conv2d(channels, channels, 1, bias=False))
            for b in bins)
        self.bottleneck = nn.Conv2d(channels * (len(bins) + 1), out, 1)

    def forward(self, feats, export_form=False):
        h, w = feats.shape[2:]
        priors = [bilinear(stage(feats), (h, w), False, export_form)
                  for stage in self.stages] + [feats]
        return F.relu(self.bottleneck(torch.cat(priors, 1)))


class PSPUpsample(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.PReLU())

    def forward(self, x, export_form=False):
        upsample, conv, bn, prelu = self.conv
        h, w = x.shape[2:]
        x = bilinear(x, (upsample.scale_factor * h, upsample.scale_factor * w),
                     upsample.align_corners, export_form)
        return parametric_relu(prelu, bn(conv(x)), export_form)


class PSPNet(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.feats = DilatedResNet18(cfg.resnet_widths)
        self.psp = PSPModule(cfg.resnet_widths[3], cfg.psp_out, cfg.psp_bins)
        self.drop_1 = nn.Dropout2d(0.3)
        u = cfg.up_widths
        self.up_1 = PSPUpsample(cfg.psp_out, u[0])
        self.up_2 = PSPUpsample(u[0], u[1])
        self.up_3 = PSPUpsample(u[1], u[2])
        self.drop_2 = nn.Dropout2d(0.15)
        self.final = nn.Sequential(nn.Conv2d(u[2], cfg.rgb_feat, 1),
                                   nn.BatchNorm2d(cfg.rgb_feat), nn.PReLU())

    def forward(self, x, export_form=False):
        return self.head(self.trunk(x, export_form), export_form)

    def trunk(self, x, export_form=False):
        """Everything before the per-pixel head: B, C, S, S."""
        p = self.drop_1(self.psp(self.feats(x), export_form))
        p = self.drop_2(self.up_1(p, export_form))
        p = self.drop_2(self.up_2(p, export_form))
        return self.drop_2(self.up_3(p, export_form))

    def head(self, p, export_form=False):
        """The per-pixel head (1x1 convolution, BN, PReLU) of B, C, H, W."""
        conv, bn, prelu = self.final
        return parametric_relu(prelu, bn(conv(p)), export_form)


class RGBExtractor(nn.Module):
    """Per-pixel features of the S x S crop, gathered at `choose`."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.model = PSPNet(cfg)

    def forward(self, rgb, choose, export_form=False):
        """Export form: the trunk's features gathered at `choose`, then the
        per-pixel head on the N picked pixels alone (`head_after_gather`)."""
        if export_form:
            return head_after_gather(self.model, rgb, choose)
        f = self.model(rgb, export_form)         # B, C, S, S
        return gather_pixels(f, choose)


def gather_pixels(f, choose):
    """B, C, H, W features at the (B, N) flat pixel indices `choose`: B, C, N."""
    b, c = f.shape[:2]
    f = f.reshape(b, c, -1)
    idx = choose.unsqueeze(1).expand(b, c, choose.shape[1])
    return torch.gather(f, 2, idx)


def head_after_gather(psp, rgb, choose):
    """`gather_pixels(psp(rgb), choose)`, the head applied after the gather:
    a 1x1 convolution, BN and PReLU act on each pixel alone, so they commute
    with picking pixels, and run on N pixels instead of S x S (the edge
    graph's last layer: 512 of 9216)."""
    picked = gather_pixels(psp.trunk(rgb, export_form=True), choose)   # B, C, N
    return psp.head(picked.unsqueeze(-1), export_form=True).squeeze(-1)


# ------------------------------------------------------------ points ----

class NormLayer(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.bn = nn.BatchNorm2d(channels)

    def forward(self, x):
        return self.bn(x)


class ConvBNReLU(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 1, bias=False)
        self.normlayer = NormLayer(cout)

    def forward(self, x):
        return F.relu(self.normlayer(self.conv(x)))


class SharedMLP(nn.Module):
    """1x1 convolutions with BN and ReLU, children named layer0, layer1, ..."""

    def __init__(self, widths):
        super().__init__()
        for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):
            self.add_module(f"layer{i}", ConvBNReLU(cin, cout))

    def forward(self, x):
        for layer in self.children():
            x = layer(x)
        return x


def gather_points(x, idx):
    """x: B, N, C; idx: B, ... (long, into N) -> B, ..., C. Rows of the
    flattened (B·N, C) array picked by one Gather: runtimes copy whole rows,
    where an element-wise gather would need an index per channel."""
    b, n, c = x.shape
    offset = (torch.arange(b) * n).view(b, *([1] * (idx.dim() - 1)))
    rows = (idx + offset).reshape(-1)
    return x.reshape(b * n, c)[rows].reshape(*idx.shape, c)


def first_layer_before_grouping(layer, xyz, feats, new_xyz, g):
    """A scale's first ConvBNReLU on its grouped neighbours,
    relu(BN(W · [xyz[g] - centre; feats[g]])), as B, C0, M, K, with the
    product taken before the grouping (eval mode: BN folded into W and a
    bias b): W·[xyz; feats] once per source point (N of them, not M·K
    neighbours), rows picked by g, minus (W_xyz·centre - b). Exact: a
    linear map commutes with picking rows."""
    bn = layer.normlayer.bn
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = layer.conv.weight[:, :, 0, 0] * scale[:, None]           # C0, 3 + C
    bias = bn.bias - bn.running_mean * scale
    points = xyz if feats is None else torch.cat([xyz, feats], -1)  # B, N, 3 + C
    per_point = points @ w.t()                                   # B, N, C0
    # The centre's term and the bias are per centroid: one subtraction over
    # the M·K neighbours.
    offset = new_xyz @ w[:, :3].t() - bias                       # B, M, C0
    x = gather_points(per_point, g) - offset.unsqueeze(2)        # B, M, K, C0
    return F.relu(x).permute(0, 3, 1, 2)


def first_layer_grouped(layer, xyz, feats, new_xyz, g):
    """A scale's first ConvBNReLU on its grouped neighbours,
    relu(BN(W · [xyz[g] - centre; feats[g]])), as B, C0, M, K: the
    product (no bias) taken once per source point, its rows picked by g,
    minus W_xyz·centre, then BN (batch statistics in training) and ReLU.
    The same values as grouping first, for a tenth of the products."""
    w = layer.conv.weight[:, :, 0, 0]                            # C0, 3 + C
    points = xyz if feats is None else torch.cat([xyz, feats], -1)
    per_point = points @ w.t()                                   # B, N, C0
    x = gather_points(per_point, g) - (new_xyz @ w[:, :3].t()).unsqueeze(2)
    return F.relu(layer.normlayer(x.permute(0, 3, 1, 2).contiguous()))


class SAModuleMSG(nn.Module):
    def __init__(self, cin, mlps):
        super().__init__()
        self.mlps = nn.ModuleList(SharedMLP((cin + 3,) + tuple(m)) for m in mlps)

    def forward(self, xyz, feats, centroids, groups, export_form=False):
        """xyz: B, N, 3; feats: B, N, C or None; centroids: B, M (indices
        into xyz); groups: one B, M, K index tensor per scale."""
        new_xyz = gather_points(xyz, centroids)                 # B, M, 3
        outs = []
        for mlp, g in zip(self.mlps, groups):
            if export_form:
                layers = list(mlp.children())
                x = first_layer_before_grouping(layers[0], xyz, feats, new_xyz, g)
                for layer in layers[1:]:
                    x = layer(x)
            else:
                layers = list(mlp.children())
                x = first_layer_grouped(layers[0], xyz, feats, new_xyz, g)
                for layer in layers[1:]:
                    x = layer(x)                                # B, C', M, K
            outs.append(max_over_neighbours(x, export_form))    # B, C', M
        return new_xyz, torch.cat(outs, 1).transpose(1, 2)      # B, M, C


class FPModule(nn.Module):
    def __init__(self, widths):
        super().__init__()
        self.mlp = SharedMLP(widths)

    def forward(self, skip, known_feats, nn_idx, nn_weight):
        """Interpolates `known_feats` (B, M, C) to the N points with their
        three nearest known points `nn_idx` (B, N, 3) and inverse-distance
        weights `nn_weight` (B, N, 3), concatenated with `skip` (B, N, C')."""
        interp = (gather_points(known_feats, nn_idx) * nn_weight.unsqueeze(-1)).sum(2)
        x = interp if skip is None else torch.cat([interp, skip], -1)
        return self.mlp(x.transpose(1, 2).unsqueeze(-1))[..., 0].transpose(1, 2)


class PointNet2MSG(nn.Module):
    """Per-point features (B, C, N) of centred points, from precomputed
    sampling and grouping indices (`training.prep.pointnet_indices`)."""

    def __init__(self, cfg: Config):
        super().__init__()
        sa_modules, cin, outs = [], 0, []
        for level in cfg.sa:
            sa_modules.append(SAModuleMSG(cin, level.mlps))
            cin = sum(m[-1] for m in level.mlps)
            outs.append(cin)
        self.SA_modules = nn.ModuleList(sa_modules)
        fp_modules = []
        for i, widths in enumerate(cfg.fp):
            coarser = outs[-1] if i == len(cfg.fp) - 1 else cfg.fp[i + 1][-1]
            skip = 0 if i == 0 else outs[i - 1]
            fp_modules.append(FPModule((coarser + skip,) + tuple(widths)))
        self.FP_modules = nn.ModuleList(fp_modules)

    def forward(self, xyz, idx, export_form=False):
        xyzs, feats = [xyz], [None]
        for level, sa in enumerate(self.SA_modules):
            new_xyz, f = sa(xyzs[-1], feats[-1], idx["centroids"][level], idx["groups"][level],
                            export_form)
            xyzs.append(new_xyz)
            feats.append(f)
        for i in range(len(self.FP_modules) - 1, -1, -1):
            feats[i] = self.FP_modules[i](feats[i], feats[i + 1],
                                          idx["nn_idx"][i], idx["nn_weight"][i])
        return feats[0].transpose(1, 2)


# --------------------------------------------------------------- IST ----

def conv_mlp(widths, last_relu=True):
    """1x1 Conv1d layers with ReLU between (and after the last, unless not
    `last_relu`): Sequential indices 0, 2, 4, ... hold the convolutions."""
    layers = []
    for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Conv1d(cin, cout, 1))
        if last_relu or i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def linear_head(widths):
    layers = []
    for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(cin, cout))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def with_mean(x):
    """Concatenates the mean over points to every point: B, C, N -> B, 2C, N."""
    return torch.cat([x, x.mean(2, keepdim=True).expand_as(x)], 1)


def mean_concat_mlp(mlp, x, export_form):
    """`mlp(with_mean(x))`. Export form: the first convolution's weights
    are split, W·[x; g] + b = W_x·x + (W_g·g + b) with g the mean over
    points computed once: algebraically the same, half the work, and a
    graph tract optimises (it cannot fold the expanded mean into a 1x1
    convolution)."""
    if not export_form:
        return mlp(with_mean(x))
    first, rest = mlp[0], mlp[1:]
    c = first.in_channels // 2  # a constant: the exported weights are split initializers
    w_x, w_g = first.weight[:, :c], first.weight[:, c:]
    g = x.mean(2, keepdim=True)
    y = F.conv1d(x, w_x) + F.conv1d(g, w_g, first.bias)
    return rest(y)


class FeatureRefine(nn.Module):
    """The implicit space transformation: camera-space features to
    world-space features F_Q~ and world coordinates Q~ per category."""

    def __init__(self, cfg: Config):
        super().__init__()
        c_rgb, c_pts = cfg.rgb_feat, cfg.fp[0][-1]
        self.pts_mlp1 = conv_mlp((3,) + cfg.pe)
        self.deform_mlp1 = conv_mlp((c_pts + c_rgb + cfg.pe[-1],) + cfg.ist_local)
        self.deform_mlp2 = conv_mlp((2 * cfg.ist_local[-1],) + cfg.ist_world)
        self.pred_nocs = conv_mlp((cfg.ist_world[-1],) + cfg.nocs_head + (3 * cfg.n_categories,),
                                  last_relu=False)
        self.n_categories = cfg.n_categories

    def forward(self, pts, f_rgb, f_pts, category, export_form=False):
        f_e = self.pts_mlp1(pts.transpose(1, 2))
        f_l = self.deform_mlp1(torch.cat([f_pts, f_rgb, f_e], 1))
        f_q = mean_concat_mlp(self.deform_mlp2, f_l, export_form)
        q = self.pred_nocs(f_q)                                   # B, 3K, N
        b, _, n = q.shape
        q = q.view(b, self.n_categories, 3, n)
        pick = category.view(b, 1, 1, 1).expand(b, 1, 3, n)
        q = torch.gather(q, 1, pick)[:, 0].transpose(1, 2)        # B, N, 3
        return f_q, q


class ImplicitTransform(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.feature_refine = FeatureRefine(cfg)

    def forward(self, pts, f_rgb, f_pts, category, export_form=False):
        return self.feature_refine(pts, f_rgb, f_pts, category, export_form)


def rotation_from_6d(r):
    """y = b/|b|, z = (a x y)/|a x y|, x = y x z; R = [x y z] (columns)."""
    a, b = r[:, :3], r[:, 3:]
    y = F.normalize(b, dim=1)
    z = F.normalize(torch.cross(a, y, dim=1), dim=1)
    x = torch.cross(y, z, dim=1)
    return torch.stack([x, y, z], 2)


class PoseHeads(nn.Module):
    """Per-point MLP, mean concatenation, MLP, average pool and the three
    heads (rotation 6D, translation, size). `inputs` sums the input widths."""

    def __init__(self, cfg: Config, inputs):
        super().__init__()
        self.pose_mlp1 = conv_mlp((inputs,) + cfg.pose_mlp1)
        self.pose_mlp2 = conv_mlp((2 * cfg.pose_mlp1[-1],) + cfg.pose_mlp2)
        h = (cfg.pose_mlp2[-1],) + cfg.head
        self.rotation_estimator = linear_head(h + (6,))
        self.translation_estimator = linear_head(h + (3,))
        self.size_estimator = linear_head(h + (3,))

    def pose(self, x, export_form=False):
        x = mean_concat_mlp(self.pose_mlp2, self.pose_mlp1(x), export_form).mean(2)
        r = rotation_from_6d(self.rotation_estimator(x))
        return r, self.translation_estimator(x), self.size_estimator(x)


class HeavyEstimator(PoseHeads):
    """[F_I, PE(P), F_P, PE(Q), F_Q] -> pose (the main estimator, and the
    world-space enhancer's)."""

    def __init__(self, cfg: Config):
        c_rgb, c_pts = cfg.rgb_feat, cfg.fp[0][-1]
        super().__init__(cfg, c_rgb + 2 * cfg.pe[-1] + c_pts + cfg.ist_world[-1])
        self.pts_mlp1 = conv_mlp((3,) + cfg.pe)
        self.pts_mlp2 = conv_mlp((3,) + cfg.pe)

    def forward(self, pts, f_rgb, f_pts, q, f_q, export_form=False):
        e_p = self.pts_mlp1(pts.transpose(1, 2))
        e_q = self.pts_mlp2(q.transpose(1, 2))
        return self.pose(torch.cat([f_rgb, e_p, f_pts, e_q, f_q], 1), export_form)


class LiteEstimator(PoseHeads):
    """[F_I, PE(P), F_P] -> pose (the camera-space enhancer)."""

    def __init__(self, cfg: Config):
        super().__init__(cfg, cfg.rgb_feat + cfg.pe[-1] + cfg.fp[0][-1])
        self.pts_mlp = conv_mlp((3,) + cfg.pe)

    def forward(self, pts, f_rgb, f_pts):
        return self.pose(torch.cat([f_rgb, self.pts_mlp(pts.transpose(1, 2)), f_pts], 1))


class WorldEnhancer(nn.Module):
    """Training only: a second PointNet++ on the ground-truth world
    coordinates Q_o gives F_Q, which supervises F_Q~; a heavy estimator on
    [F_I, P, F_P, Q_o, F_Q] is trained on the pose."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.extractor = PointNet2MSG(cfg)
        self.pose_estimator = HeavyEstimator(cfg)

    def forward(self, pts, f_rgb, f_pts, q_o, q_idx):
        f_q = self.extractor(q_o, q_idx)
        return f_q, self.pose_estimator(pts, f_rgb.detach(), f_pts.detach(), q_o, f_q)


class ISTNet(nn.Module):
    """The whole network. `forward` is inference (no enhancers): inputs are
    the S x S crop (normalised), `choose` (B, N) pixel indices into it, the
    back-projected points (B, N, 3, metres, camera frame), the category
    (B,) and the PointNet++ indices of the centred points."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.rgb_cam_extractor = RGBExtractor(cfg)
        self.pts_cam_extractor = PointNet2MSG(cfg)
        self.implicit_transform = ImplicitTransform(cfg)
        self.main_estimator = HeavyEstimator(cfg)
        self.cam_enhancer = LiteEstimator(cfg)
        self.world_enhancer = WorldEnhancer(cfg)

    def features(self, rgb, choose, pts, category, idx, export_form=False):
        f_rgb = self.rgb_cam_extractor(rgb, choose, export_form)
        f_pts = self.pts_cam_extractor(pts, idx, export_form)
        f_q, q = self.implicit_transform(pts, f_rgb, f_pts, category, export_form)
        return f_rgb, f_pts, f_q, q

    def forward(self, rgb, choose, points, category, idx, export_form=False):
        """Rotation (B, 3, 3), translation (B, 3), size (B, 3) and the world
        coordinates Q~ (B, N, 3). `export_form` selects the rewritten
        layers the ONNX export uses (docs/MODEL.md, "Rewrites for tract"):
        the same function, a faster graph."""
        centre = points.mean(1, keepdim=True)
        pts = points - centre
        f_rgb, f_pts, f_q, q = self.features(rgb, choose, pts, category, idx, export_form)
        r, t, s = self.main_estimator(pts, f_rgb, f_pts, q, f_q, export_form)
        return r, t + centre[:, 0], s, q


def inference_parameters(model: ISTNet):
    """Number of parameter and buffer values the inference graph uses."""
    skip = ("cam_enhancer.", "world_enhancer.")
    return sum(v.numel() for k, v in model.state_dict().items() if not k.startswith(skip))
