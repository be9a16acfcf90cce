"""Independent reference for `istnet eval`: the published REAL275 evaluation
(NOCS, CVPR 2019, as used unchanged by IST-Net and the papers it compares
with), restated in numpy step by step, and a generator of random evaluation
cases in the combined JSON format of docs/EVALUATION.md.

    python nocs_eval.py case --seed 7 --images 150 --out case.json
    python nocs_eval.py score case.json --out expected.json

`score` writes, for the legacy IoU (the published one) and the corrected
axis-aligned IoU, the AP of every class and of the mean on the published
grids. tests/eval_reference.rs compares the Rust evaluator with these files
bit for bit; .ci/run regenerates them with numpy and diffs.

Semantics kept from the published code, which ran on numpy 1.x: IoU stored
as float32 and compared with float64 thresholds (numpy 2 would compare in
float32: `float()` restores the original), recall in float32, `np.sum`'s
pairwise summation, `argsort` tie orders.
"""

import argparse
import json
import math
import random

import numpy as np

SYNSET_NAMES = ["BG", "bottle", "bowl", "camera", "can", "laptop", "mug"]
SYMMETRIC = ["bottle", "bowl", "can"]


def get_3d_bbox(size):
    """The 8 corners (3x8) of a box of extents `size`, published order."""
    s = np.asarray(size, dtype=np.float64)
    corners = np.array([
        [+s[0] / 2, +s[1] / 2, +s[2] / 2],
        [+s[0] / 2, +s[1] / 2, -s[2] / 2],
        [-s[0] / 2, +s[1] / 2, +s[2] / 2],
        [-s[0] / 2, +s[1] / 2, -s[2] / 2],
        [+s[0] / 2, -s[1] / 2, +s[2] / 2],
        [+s[0] / 2, -s[1] / 2, -s[2] / 2],
        [-s[0] / 2, -s[1] / 2, +s[2] / 2],
        [-s[0] / 2, -s[1] / 2, -s[2] / 2],
    ])
    return corners.transpose()


def transform_coordinates_3d(coordinates, srt):
    homogeneous = np.vstack([coordinates, np.ones((1, coordinates.shape[1]), dtype=np.float32)])
    moved = srt @ homogeneous
    return moved[:3, :] / moved[3, :]


def y_rotation_matrix(theta):
    return np.array([[np.cos(theta), 0, np.sin(theta), 0],
                     [0, 1, 0, 0],
                     [-np.sin(theta), 0, np.cos(theta), 0],
                     [0, 0, 0, 1]])


def box_iou(srt_1, srt_2, size_1, size_2, reduce_axis):
    """reduce_axis 0: the published reduction (over x, y, z of each corner);
    1: the corrected one (over the corners, per axis)."""
    bbox_1 = transform_coordinates_3d(get_3d_bbox(size_1), srt_1)
    bbox_2 = transform_coordinates_3d(get_3d_bbox(size_2), srt_2)
    max_1, min_1 = np.amax(bbox_1, axis=reduce_axis), np.amin(bbox_1, axis=reduce_axis)
    max_2, min_2 = np.amax(bbox_2, axis=reduce_axis), np.amin(bbox_2, axis=reduce_axis)
    overlap_min = np.maximum(min_1, min_2)
    overlap_max = np.minimum(max_1, max_2)
    if np.amin(overlap_max - overlap_min) < 0:
        intersection = 0
    else:
        intersection = np.prod(overlap_max - overlap_min)
    union = np.prod(max_1 - min_1) + np.prod(max_2 - min_2) - intersection
    return intersection / union


def compute_3d_iou(srt_1, srt_2, size_1, size_2, class_1, class_2, handle_visibility, reduce_axis):
    symmetric = (class_1 in SYMMETRIC and class_1 == class_2) or \
        (class_1 == "mug" and class_1 == class_2 and handle_visibility == 0)
    if not symmetric:
        return box_iou(srt_1, srt_2, size_1, size_2, reduce_axis)
    n = 20
    best = 0
    for i in range(n):
        rotated = srt_1 @ y_rotation_matrix(2 * math.pi * i / float(n))
        best = max(best, box_iou(rotated, srt_2, size_1, size_2, reduce_axis))
    return best


def compute_iou_matches(gt_class_ids, gt_srt, gt_size, gt_handle, pred_class_ids, pred_srt,
                        pred_size, pred_scores, iou_thresholds, reduce_axis):
    num_pred, num_gt = len(pred_class_ids), len(gt_class_ids)
    indices = np.zeros(0)
    if num_pred:
        indices = np.argsort(pred_scores)[::-1]
        pred_class_ids = pred_class_ids[indices].copy()
        pred_size = pred_size[indices].copy()
        pred_srt = pred_srt[indices].copy()
    overlaps = np.zeros((num_pred, num_gt), dtype=np.float32)
    for i in range(num_pred):
        for j in range(num_gt):
            overlaps[i, j] = compute_3d_iou(
                pred_srt[i], gt_srt[j], pred_size[i, :], gt_size[j],
                SYNSET_NAMES[pred_class_ids[i]], SYNSET_NAMES[gt_class_ids[j]], gt_handle[j],
                reduce_axis)
    pred_matches = -1 * np.ones([len(iou_thresholds), num_pred])
    gt_matches = -1 * np.ones([len(iou_thresholds), num_gt])
    for s, threshold in enumerate(iou_thresholds):
        for i in range(indices.shape[0]):
            sorted_ixs = np.argsort(overlaps[i])[::-1]
            low = np.where(overlaps[i, sorted_ixs] < 0)[0]
            if low.size > 0:
                sorted_ixs = sorted_ixs[:low[0]]
            for j in sorted_ixs:
                if gt_matches[s, j] > -1:
                    continue
                iou = float(overlaps[i, j])
                if iou < threshold:
                    break
                if not pred_class_ids[i] == gt_class_ids[j]:
                    continue
                if iou > threshold:
                    gt_matches[s, j] = i
                    pred_matches[s, i] = j
                    break
    return gt_matches, pred_matches, indices


def compute_rt_errors(srt_1, srt_2, class_id, handle_visibility):
    r1 = srt_1[:3, :3] / np.cbrt(np.linalg.det(srt_1[:3, :3]))
    t1 = srt_1[:3, 3]
    r2 = srt_2[:3, :3] / np.cbrt(np.linalg.det(srt_2[:3, :3]))
    t2 = srt_2[:3, 3]
    name = SYNSET_NAMES[class_id]
    if name in SYMMETRIC or (name == "mug" and handle_visibility == 0):
        y = np.array([0, 1, 0])
        y1, y2 = r1 @ y, r2 @ y
        cos_theta = y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2))
    else:
        r = r1 @ r2.transpose()
        cos_theta = (np.trace(r) - 1) / 2
    theta = np.arccos(np.clip(cos_theta, -1.0, 1.0)) * 180 / np.pi
    shift = np.linalg.norm(t1 - t2) * 100
    return np.array([theta, shift])


def compute_rt_matches(overlaps, pred_class_ids, gt_class_ids, degrees, shifts):
    num_pred, num_gt = len(pred_class_ids), len(gt_class_ids)
    pred_matches = -1 * np.ones((len(degrees), len(shifts), num_pred))
    gt_matches = -1 * np.ones((len(degrees), len(shifts), num_gt))
    if num_pred == 0 or num_gt == 0:
        return gt_matches, pred_matches
    for d, degree in enumerate(degrees):
        for s, shift in enumerate(shifts):
            for i in range(num_pred):
                sorted_ixs = np.argsort(np.sum(overlaps[i, :, :], axis=-1))
                for j in sorted_ixs:
                    if gt_matches[d, s, j] > -1 or pred_class_ids[i] != gt_class_ids[j]:
                        continue
                    if overlaps[i, j, 0] > degree or overlaps[i, j, 1] > shift:
                        continue
                    gt_matches[d, s, j] = i
                    pred_matches[d, s, i] = j
                    break
    return gt_matches, pred_matches


def compute_ap(pred_matches, pred_scores, gt_matches):
    order = np.argsort(pred_scores)[::-1]
    pred_matches = pred_matches[order]
    precisions = np.cumsum(pred_matches > -1) / (np.arange(len(pred_matches)) + 1)
    recalls = np.cumsum(pred_matches > -1).astype(np.float32) / len(gt_matches)
    precisions = np.concatenate([[0], precisions, [0]])
    recalls = np.concatenate([[0], recalls, [1]])
    for i in range(len(precisions) - 2, -1, -1):
        precisions[i] = np.maximum(precisions[i], precisions[i + 1])
    indices = np.where(recalls[1:] != recalls[:-1])[0] + 1
    return np.sum((recalls[indices] - recalls[indices - 1]) * precisions[indices])


def compute_map(images, reduce_axis):
    """The published compute_mAP with use_matches_for_pose=True, on the
    published grids. Returns iou_aps [8, 101] and pose_aps [8, 62, 22]
    (rows 1..6 the classes, row 7 their mean)."""
    degrees = list(range(0, 61, 1)) + [360]
    shifts = [i / 2 for i in range(21)] + [100]
    iou_thresholds = [i / 100 for i in range(101)]
    pose_index = iou_thresholds.index(0.1)
    n_cls = len(SYNSET_NAMES)
    iou_pred = [[] for _ in range(n_cls)]
    iou_scores = [[] for _ in range(n_cls)]
    iou_gt = [[] for _ in range(n_cls)]
    pose_pred = [[] for _ in range(n_cls)]
    pose_scores = [[] for _ in range(n_cls)]
    pose_gt = [[] for _ in range(n_cls)]
    for r in images:
        gt_ids, gt_srt, gt_size, gt_handle = (
            r["gt_class_ids"], r["gt_RTs"], r["gt_scales"], r["gt_handle_visibility"])
        pred_ids, pred_srt, pred_size, pred_scores = (
            r["pred_class_ids"], r["pred_RTs"], r["pred_scales"], r["pred_scores"])
        if len(gt_ids) == 0 and len(pred_ids) == 0:
            continue
        for c in range(1, n_cls):
            g = gt_ids == c
            p = pred_ids == c
            c_gt_ids, c_gt_srt, c_gt_size = gt_ids[g], gt_srt[g], gt_size[g]
            c_gt_handle = gt_handle[g] if SYNSET_NAMES[c] == "mug" else np.ones_like(c_gt_ids)
            c_pred_ids, c_pred_srt = pred_ids[p], pred_srt[p]
            c_pred_size, c_pred_scores = pred_size[p], pred_scores[p]
            gt_m, pred_m, order = compute_iou_matches(
                c_gt_ids, c_gt_srt, c_gt_size, c_gt_handle, c_pred_ids, c_pred_srt,
                c_pred_size, c_pred_scores, iou_thresholds, reduce_axis)
            if len(order):
                c_pred_ids, c_pred_srt = c_pred_ids[order], c_pred_srt[order]
                c_pred_scores = c_pred_scores[order]
            iou_pred[c].append(pred_m)
            iou_scores[c].append(np.tile(c_pred_scores, (len(iou_thresholds), 1)))
            iou_gt[c].append(gt_m)
            kept_pred = pred_m[pose_index, :] > -1
            kept_gt = gt_m[pose_index, :] > -1
            c_pred_ids, c_pred_srt = c_pred_ids[kept_pred], c_pred_srt[kept_pred]
            c_pred_scores = c_pred_scores[kept_pred]
            c_gt_ids, c_gt_srt = c_gt_ids[kept_gt], c_gt_srt[kept_gt]
            c_gt_handle = c_gt_handle[kept_gt]
            errors = np.zeros((len(c_pred_ids), len(c_gt_ids), 2))
            for i in range(len(c_pred_ids)):
                for j in range(len(c_gt_ids)):
                    errors[i, j, :] = compute_rt_errors(
                        c_pred_srt[i], c_gt_srt[j], c_gt_ids[j], c_gt_handle[j])
            gt_m, pred_m = compute_rt_matches(errors, c_pred_ids, c_gt_ids, degrees, shifts)
            pose_pred[c].append(pred_m)
            pose_scores[c].append(np.tile(c_pred_scores, (len(degrees), len(shifts), 1)))
            pose_gt[c].append(gt_m)
    iou_aps = np.zeros((n_cls + 1, len(iou_thresholds)))
    pose_aps = np.zeros((n_cls + 1, len(degrees), len(shifts)))
    for c in range(1, n_cls):
        pm = np.concatenate(iou_pred[c], axis=-1)
        ps = np.concatenate(iou_scores[c], axis=-1)
        gm = np.concatenate(iou_gt[c], axis=-1)
        for s in range(len(iou_thresholds)):
            iou_aps[c, s] = compute_ap(pm[s, :], ps[s, :], gm[s, :])
        pm = np.concatenate(pose_pred[c], axis=-1)
        ps = np.concatenate(pose_scores[c], axis=-1)
        gm = np.concatenate(pose_gt[c], axis=-1)
        for i in range(len(degrees)):
            for j in range(len(shifts)):
                pose_aps[c, i, j] = compute_ap(pm[i, j, :], ps[i, j, :], gm[i, j, :])
    iou_aps[-1, :] = np.mean(iou_aps[1:-1, :], axis=0)
    for i in range(len(degrees)):
        for j in range(len(shifts)):
            pose_aps[-1, i, j] = np.mean(pose_aps[1:-1, i, j])
    return iou_aps, pose_aps


def to_arrays(entry):
    """One combined-format image (sRT form) as the published result dict."""
    def srt(o):
        return np.array(o["sRT"], dtype=np.float64)
    gt, pred = entry["gt"], entry["pred"]
    name_to_id = {n: i for i, n in enumerate(SYNSET_NAMES)}
    return {
        "gt_class_ids": np.array([name_to_id[o["category"]] for o in gt], dtype=np.int32),
        "gt_RTs": np.array([srt(o) for o in gt]).reshape(-1, 4, 4),
        "gt_scales": np.array([o["scales"] for o in gt], dtype=np.float64).reshape(-1, 3),
        "gt_handle_visibility": np.array(
            [1 if o.get("handle_visible", True) else 0 for o in gt], dtype=np.int32),
        "pred_class_ids": np.array([name_to_id[o["category"]] for o in pred], dtype=np.int32),
        "pred_RTs": np.array([srt(o) for o in pred]).reshape(-1, 4, 4),
        "pred_scales": np.array([o["scales"] for o in pred], dtype=np.float64).reshape(-1, 3),
        "pred_scores": np.array([o["score"] for o in pred], dtype=np.float64),
    }


# Typical extents (m) per category, to make realistic boxes.
BASE_SIZE = {
    "bottle": (0.07, 0.22, 0.07), "bowl": (0.16, 0.07, 0.16), "camera": (0.12, 0.09, 0.10),
    "can": (0.07, 0.12, 0.07), "laptop": (0.30, 0.20, 0.25), "mug": (0.12, 0.09, 0.09),
}


def random_rotation(rng):
    q = [rng.gauss(0, 1) for _ in range(4)]
    n = math.sqrt(sum(v * v for v in q))
    w, x, y, z = (v / n for v in q)
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]


def axis_angle(axis, angle):
    n = math.sqrt(sum(v * v for v in axis))
    x, y, z = (v / n for v in axis)
    c, s, t = math.cos(angle), math.sin(angle), 1 - math.cos(angle)
    return [[t * x * x + c, t * x * y - s * z, t * x * z + s * y],
            [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
            [t * x * z - s * y, t * y * z + s * x, t * z * z + c]]


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def box_entry(rng, category, rotation, translation, size):
    scale = math.sqrt(sum(v * v for v in size))
    srt = [[round(scale * rotation[i][j], 9) for j in range(3)] + [round(translation[i], 9)]
           for i in range(3)] + [[0, 0, 0, 1]]
    return {"category": category, "sRT": srt, "scales": [round(v / scale, 9) for v in size]}


def generate_case(seed, n_images):
    rng = random.Random(seed)
    names = SYNSET_NAMES[1:]
    images = []
    for index in range(n_images):
        rot_sigma = rng.choice([1.5, 4.0, 10.0, 25.0])
        shift_sigma = rng.choice([0.004, 0.012, 0.03, 0.06])
        size_sigma = rng.choice([0.03, 0.1, 0.25])
        gt, pred = [], []
        for _ in range(rng.randint(2, 7)):
            category = rng.choice(names)
            rotation = random_rotation(rng)
            translation = [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.3)]
            size = [b * rng.uniform(0.7, 1.3) for b in BASE_SIZE[category]]
            g = box_entry(rng, category, rotation, translation, size)
            if category == "mug":
                g["handle_visible"] = rng.random() < 0.6
            gt.append(g)
            for copy in range(2):
                if rng.random() > (0.85 if copy == 0 else 0.12):
                    continue
                angle = abs(rng.gauss(0, math.radians(rot_sigma)))
                axis = [rng.gauss(0, 1) for _ in range(3)]
                r = matmul(axis_angle(axis, angle), rotation)
                if category in SYMMETRIC or category == "mug":
                    r = matmul(r, axis_angle([0, 1, 0], rng.uniform(0, 2 * math.pi)))
                t = [v + rng.gauss(0, shift_sigma) for v in translation]
                s = [v * math.exp(rng.gauss(0, size_sigma)) for v in size]
                p_category = category if rng.random() > 0.05 else rng.choice(names)
                p = box_entry(rng, p_category, r, t, s)
                p["score"] = round(rng.uniform(0.3, 1.0), 9)
                pred.append(p)
        for _ in range(rng.choice([0, 0, 1, 2])):
            category = rng.choice(names)
            translation = [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.3)]
            size = [b * rng.uniform(0.7, 1.3) for b in BASE_SIZE[category]]
            p = box_entry(rng, category, random_rotation(rng), translation, size)
            p["score"] = round(rng.uniform(0.0, 0.7), 9)
            pred.append(p)
        rng.shuffle(pred)
        images.append({"image": f"case{index:04d}", "gt": gt, "pred": pred})
    return images


def score(case, modes):
    arrays = [to_arrays(entry) for entry in case]
    out = {}
    for mode, axis in (("legacy", 0), ("aabb", 1)):
        if mode not in modes:
            continue
        iou_aps, pose_aps = compute_map(arrays, axis)
        rows = {SYNSET_NAMES[c]: {"iou_ap": iou_aps[c].tolist(), "pose_ap": pose_aps[c].tolist()}
                for c in range(1, len(SYNSET_NAMES))}
        rows["mean"] = {"iou_ap": iou_aps[-1].tolist(), "pose_ap": pose_aps[-1].tolist()}
        out[mode] = rows
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("case", help="write a random case (combined JSON, sRT form)")
    c.add_argument("--seed", type=int, default=7)
    c.add_argument("--images", type=int, default=150)
    c.add_argument("--out", required=True)
    s = sub.add_parser("score", help="score a case with the published protocol")
    s.add_argument("case")
    s.add_argument("--out", required=True)
    s.add_argument("--modes", default="legacy,aabb", help="comma-separated: legacy, aabb")
    args = parser.parse_args()
    if args.command == "case":
        with open(args.out, "w") as f:
            json.dump(generate_case(args.seed, args.images), f, separators=(",", ":"))
            f.write("\n")
    else:
        with open(args.case) as f:
            case = json.load(f)
        with open(args.out, "w") as f:
            json.dump(score(case, args.modes.split(",")), f, separators=(",", ":"))
            f.write("\n")


if __name__ == "__main__":
    main()
