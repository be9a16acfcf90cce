"""The per-object input preparation restated in numpy: the independent
reference for the Rust implementation (src/prep.rs, the one the runtime and
`istnet dataset` run), with the same rules step by step (docs/MODEL.md,
"Inputs"), the same seeded random draws and the same float order.

Python never prepares training inputs (the dataset is written by
`istnet dataset`); this module is for the tests, the export's test vectors
and the calibration inputs.
"""

import json
from pathlib import Path

import numpy as np

MAX_WINDOW = 440
MIN_PIXELS = 16
WINDOW_STEP = 40
MASK64 = (1 << 64) - 1


def _mix64(x):
    x = (x + 0x9E3779B97F4A7C15) & MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & MASK64
    return x ^ (x >> 31)


def derive(seed, stream):
    """The simulator's `derive`: an independent stream seed."""
    return _mix64(seed ^ _mix64(stream))


class Rng:
    """xoshiro256** seeded by SplitMix64, as src/sim/rng.rs."""

    def __init__(self, seed):
        x, self.s = seed, []
        for _ in range(4):
            x = (x + 0x9E3779B97F4A7C15) & MASK64
            self.s.append(_mix64(x))

    def next_u64(self):
        s = self.s
        rotl = lambda v, k: ((v << k) | (v >> (64 - k))) & MASK64
        result = (rotl((s[1] * 5) & MASK64, 7) * 9) & MASK64
        t = (s[1] << 17) & MASK64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 45)
        return result

    def index(self, n):
        return self.next_u64() % n


def window(y1, x1, y2, x2, width, height):
    """(top, left, side) of the crop window of a box with exclusive ends."""
    side = min((max(y2 - y1, x2 - x1) // WINDOW_STEP + 1) * WINDOW_STEP, MAX_WINDOW, width, height)
    half = side // 2
    top = min(max((y1 + y2) // 2 - half, 0), height - side)
    left = min(max((x1 + x2) // 2 - half, 0), width - side)
    return top, left, side


def mask_window(mask, instance):
    rows, cols = np.nonzero(mask == instance)
    if rows.size == 0:
        return None
    h, w = mask.shape
    return window(int(rows.min()), int(cols.min()), int(rows.max()) + 1, int(cols.max()) + 1, w, h)


def sample(valid, n, rng):
    """N flat window indices from the valid ones (ascending)."""
    valid = list(valid)
    count = len(valid)
    if count >= n:
        for i in range(n):
            j = i + rng.index(count - i)
            valid[i], valid[j] = valid[j], valid[i]
        return np.sort(np.array(valid[:n], dtype=np.int64))
    extra = [valid[rng.index(count)] for _ in range(n - count)]
    return np.array(valid + extra, dtype=np.int64)


def resize(window_rgb, s):
    """Bilinear S x S resize with half-pixel centres, f64, rounded to u8."""
    side = window_rgb.shape[0]
    src = np.maximum((np.arange(s, dtype=np.float64) + 0.5) * (side / s) - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), side - 1)
    i1 = np.minimum(i0 + 1, side - 1)
    frac = src - i0
    px = window_rgb.astype(np.float64)
    fx = frac[None, :, None]
    upper = (1.0 - fx) * px[i0][:, i0] + fx * px[i0][:, i1]
    lower = (1.0 - fx) * px[i1][:, i0] + fx * px[i1][:, i1]
    fy = frac[:, None, None]
    v = (1.0 - fy) * upper + fy * lower
    return np.clip(np.floor(v + 0.5), 0, 255).astype(np.uint8)


def normalise(crop_u8, mean, std):
    """(v / 255 - mean) / std in f32, channels first."""
    x = crop_u8.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def centre(points):
    """The f64 mean summed in order (cumsum is sequential), as f32."""
    return (np.cumsum(points.astype(np.float64), axis=0)[-1] / len(points)).astype(np.float32)


def prepare(rgb, depth_mm, mask, instance, intrinsics, n, s, seed, mean, std):
    """One object's inputs, or the reason it has none: a dict with
    `window`, `choose_window`, `choose`, `points`, `crop_u8`, `rgb`."""
    fx, fy, cx, cy = intrinsics
    win = mask_window(mask, instance)
    if win is None:
        return "empty mask"
    top, left, side = win
    m = mask[top:top + side, left:left + side] == instance
    d = depth_mm[top:top + side, left:left + side]
    valid = np.flatnonzero(m & (d > 0))
    if valid.size <= MIN_PIXELS:
        return f"{valid.size} pixels"
    k = sample(valid.tolist(), n, Rng(seed))
    row, col = k // side, k % side
    z = d.reshape(-1)[k].astype(np.float64) / 1000.0
    x = ((left + col).astype(np.float64) - cx) * z / fx
    y = ((top + row).astype(np.float64) - cy) * z / fy
    crop = resize(rgb[top:top + side, left:left + side], s)
    ratio = s / side
    choose = (np.floor(row * ratio) * s + np.floor(col * ratio)).astype(np.int64)
    return {"window": win, "choose_window": k, "choose": choose,
            "points": np.stack([x, y, z], 1).astype(np.float32),
            "crop_u8": crop, "rgb": normalise(crop, mean, std)}


# ------------------------------------------------- PointNet++ indices ----

def _sq(a, b):
    """Squared distances of points a (.., 3) to b (.., 3) in f32, summed
    x, y, z in that order."""
    d = (a - b).astype(np.float32)
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def farthest_point_sample(xyz, m):
    """Indices (m,) of farthest point sampling from point 0; the first of
    the largest distances wins."""
    dist = np.full(len(xyz), 1e10, dtype=np.float32)
    idx = np.zeros(m, dtype=np.int64)
    far = 0
    for i in range(m):
        idx[i] = far
        dist = np.minimum(dist, _sq(xyz, xyz[far]))
        far = int(np.argmax(dist))
    return idx


def ball_query(xyz, new_xyz, radius, k):
    """(M, k): per centroid the first k points within `radius` in point
    order, padded with the first one."""
    limit = np.float32(radius * radius)
    out = np.zeros((len(new_xyz), k), dtype=np.int64)
    for m, c in enumerate(new_xyz):
        found = np.flatnonzero(_sq(c[None, :], xyz) < limit)[:k]
        out[m, :found.size] = found
        out[m, found.size:] = found[0]
    return out


def three_nn(unknown, known):
    """(N, 3) nearest known points (ties: lower index first) and the
    weights 1 / (d + 1e-8) normalised to sum 1, in f32."""
    d2 = _sq(unknown[:, None, :], known[None, :, :])
    idx = np.argsort(d2, axis=1, kind="stable")[:, :3]
    d = np.take_along_axis(d2, idx, 1)
    recip = np.float32(1.0) / (np.sqrt(np.maximum(d, 0)) + np.float32(1e-8))
    total = recip[:, 0] + recip[:, 1] + recip[:, 2]
    return idx, (recip / total[:, None]).astype(np.float32)


def pointnet_indices(levels, xyz):
    """All indices of one cloud (N, 3) f32: `levels` a list of (npoint,
    radii, nsamples). Returns dict of lists like training.model expects,
    unbatched numpy arrays."""
    xyz = np.asarray(xyz, dtype=np.float32)
    centroids, groups, clouds = [], [], [xyz]
    for npoint, radii, nsamples in levels:
        c = farthest_point_sample(clouds[-1], npoint)
        new_xyz = clouds[-1][c]
        centroids.append(c)
        groups.append([ball_query(clouds[-1], new_xyz, r, k) for r, k in zip(radii, nsamples)])
        clouds.append(new_xyz)
    nn_idx, nn_weight = [], []
    for i in range(len(levels)):
        a, w = three_nn(clouds[i], clouds[i + 1])
        nn_idx.append(a)
        nn_weight.append(w)
    return {"centroids": centroids, "groups": groups, "nn_idx": nn_idx, "nn_weight": nn_weight}


def config_levels(cfg, radii=None):
    """(npoint, radii, nsamples) per level of a training.config.Config."""
    radii = radii or [level.radii for level in cfg.sa]
    return [(level.npoint, r, level.nsamples) for level, r in zip(cfg.sa, radii)]


def batched_indices(cfg, points, radii=None):
    """Indices for a batch of clouds (B, N, 3) as torch tensors shaped
    (B, ...), each cloud centred by `centre` first unless `radii` is
    given (the world-space enhancer's clouds are used as they are)."""
    import torch
    per = []
    for p in np.asarray(points, dtype=np.float32):
        q = p if radii else p - centre(p)
        per.append(pointnet_indices(config_levels(cfg, radii), q))
    stack = lambda xs: torch.from_numpy(np.stack(xs))
    return {
        "centroids": [stack([o["centroids"][l] for o in per]) for l in range(len(cfg.sa))],
        "groups": [[stack([o["groups"][l][s] for o in per]) for s in range(len(cfg.sa[l].radii))]
                   for l in range(len(cfg.sa))],
        "nn_idx": [stack([o["nn_idx"][i] for o in per]) for i in range(len(cfg.fp))],
        "nn_weight": [stack([o["nn_weight"][i] for o in per]) for i in range(len(cfg.fp))],
    }


# ------------------------------------------------------------ fixture ----

FIXTURE_LEVELS = [(32, (0.01, 0.02), (4, 8)), (16, (0.02, 0.04), (4, 8)),
                  (8, (0.04, 0.08), (4, 8)), (4, (0.08, 0.16), (4, 8))]
FIXTURE_POINTS = 64
EDGE_LEVELS = [(256, (0.01, 0.02), (16, 32)), (128, (0.02, 0.04), (16, 32)),
               (64, (0.04, 0.08), (16, 32)), (32, (0.08, 0.16), (16, 32))]
# Objects whose indices the fixture holds (the clouds test the indices'
# hard cases; these, the full edge sizes on real points).
INDEXED_OBJECTS = 3
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def random_cloud(rng, case):
    """Clouds with the hard cases: ties on a 1 cm grid, duplicate points,
    a tight cluster and a spread one."""
    n = FIXTURE_POINTS
    kind = case % 4
    if kind == 0:
        p = rng.normal(0, 0.05, (n, 3))
    elif kind == 1:
        p = rng.integers(-5, 6, (n, 3)) * 0.01
    elif kind == 2:
        p = rng.normal(0, 0.03, (n, 3))
        p[n // 2:] = p[rng.integers(0, n // 2, n - n // 2)]
    else:
        p = rng.normal(0, 0.004, (n, 3))
    return p.astype(np.float32)


def read_frame(directory, index):
    from PIL import Image
    stem = Path(directory) / f"{index:04d}"
    rgb = np.asarray(Image.open(f"{stem}_color.png").convert("RGB"))
    depth = np.asarray(Image.open(f"{stem}_depth.png")).astype(np.uint16)
    mask = np.asarray(Image.open(f"{stem}_mask.png"))
    meta = json.loads(Path(f"{stem}_label.json").read_text())
    return rgb, depth, mask, meta


def index_arrays(prefix, idx, out):
    for level, c in enumerate(idx["centroids"]):
        out.setdefault(f"{prefix}sa{level}_centroids", []).append(c.astype(np.uint16))
        for s, g in enumerate(idx["groups"][level]):
            out.setdefault(f"{prefix}sa{level}_group{s}", []).append(g.astype(np.uint16))
    for i, (a, w) in enumerate(zip(idx["nn_idx"], idx["nn_weight"])):
        out.setdefault(f"{prefix}fp{i}_nn_idx", []).append(a.astype(np.uint16))
        out.setdefault(f"{prefix}fp{i}_nn_weight", []).append(w)


def write_fixture(out, recording, clouds=100, seed=7):
    """tests/fixtures/prep/: random clouds with their indices, and objects
    of the recording (its instances, and rectangles at the image borders,
    over the 440 px cap, with fewer than N and 16 or fewer pixels) with
    their inputs, all from this module."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    arrays = {}
    for case in range(clouds):
        p = random_cloud(rng, case)
        arrays.setdefault("cloud_points", []).append(p)
        index_arrays("cloud_", pointnet_indices(FIXTURE_LEVELS, p), arrays)
    cases = []
    intrinsics = json.loads((Path(recording) / "recording.json").read_text())["intrinsics"]
    k = (intrinsics["fx"], intrinsics["fy"], intrinsics["cx"], intrinsics["cy"])
    rects = [(0, 0, 30, 50), (450, 600, 30, 40), (5, 20, 470, 600), (200, 300, 10, 10),
             (300, 100, 3, 4), (240, 320, 60, 2)]
    for frame in range(3):
        rgb, depth, mask, meta = read_frame(recording, frame)
        for inst in meta["instances"]:
            if inst.get("category") is not None:
                cases.append({"frame": frame, "instance": inst["id"], "rect": None})
        r = rects[frame * 2:frame * 2 + 2]
        cases += [{"frame": frame, "instance": 1, "rect": list(x)} for x in r]
    for c, case in enumerate(cases):
        rgb, depth, mask, _ = read_frame(recording, case["frame"])
        if case["rect"] is not None:
            top, left, h, w = case["rect"]
            mask = np.full_like(mask, 255)
            mask[top:top + h, left:left + w] = 1
        case["seed"] = 1000 + c
        got = prepare(rgb, depth, mask, case["instance"], k, 512, 96, case["seed"],
                      IMAGENET_MEAN, IMAGENET_STD)
        if isinstance(got, str):
            case["skip"] = got
            continue
        case["window"] = list(got["window"])
        case["row"] = len(arrays.get("object_choose", []))
        for name in ("choose_window", "choose", "points", "crop_u8"):
            dtype = {"choose_window": np.uint32, "choose": np.uint32}.get(name)
            v = got[name].astype(dtype) if dtype else got[name]
            arrays.setdefault(f"object_{name}", []).append(v)
        if case["row"] == 0:
            arrays["object_rgb"] = [got["rgb"]]
        if case["row"] < INDEXED_OBJECTS:
            p = got["points"]
            index_arrays("object_", pointnet_indices(EDGE_LEVELS, p - centre(p)), arrays)
    for name, v in arrays.items():
        np.save(out / f"{name}.npy", np.stack(v))
    manifest = {"clouds": clouds, "indexed_objects": INDEXED_OBJECTS, "cloud_points": FIXTURE_POINTS,
                "cloud_levels": FIXTURE_LEVELS, "object_levels": EDGE_LEVELS,
                "recording": str(recording), "cases": cases}
    (out / "cases.json").write_text(json.dumps(manifest, indent=1) + "\n")


def main():
    import argparse
    p = argparse.ArgumentParser(description="Writes the Rust preparation's reference fixture.")
    p.add_argument("--out", default="tests/fixtures/prep")
    p.add_argument("--recording", default="tests/fixtures/sim_test_8")
    p.add_argument("--bench", action="store_true",
                   help="time the preparation of the recording's objects instead (edge sizes)")
    args = p.parse_args()
    if args.bench:
        bench(args.recording)
    else:
        write_fixture(args.out, args.recording)


def bench(recording, rounds=3):
    """Milliseconds per object of `prepare` plus the indices, edge sizes,
    over the recording's objects: the peer of `cargo bench --bench prep`."""
    import time
    info = json.loads((Path(recording) / "recording.json").read_text())
    k = info["intrinsics"]
    k = (k["fx"], k["fy"], k["cx"], k["cy"])
    objects = []
    for f in range(info["frames"]):
        rgb, depth, mask, meta = read_frame(recording, f)
        objects += [(rgb, depth, mask, x["id"]) for x in meta["instances"] if x.get("category")]
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for i, (rgb, depth, mask, inst) in enumerate(objects):
            got = prepare(rgb, depth, mask, inst, k, 512, 96, i, IMAGENET_MEAN, IMAGENET_STD)
            p = got["points"]
            pointnet_indices(EDGE_LEVELS, p - centre(p))
        best = min(best, (time.perf_counter() - t0) / len(objects))
    print(f"numpy reference, edge: {best * 1e3:.2f} ms per object "
          f"(best of {rounds} rounds over {len(objects)} objects)")


if __name__ == "__main__":
    main()
