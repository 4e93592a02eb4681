"""Probe: can image correspondences give the relative pose? SIFT (scikit-image) on the 128^2 renders of view 0
and view i, ratio-test + cross-check matches, lifted to 3D with the *ground-truth* depth (an upper bound: the
network's depth is worse), RANSAC rigid fit (3 points, 0.05 inlier distance, at least 4 inliers). Prints how many
pairs get a pose and how many of those are within 10 / 20 degrees of the true relative rotation.
Usage: DATASET N_OBJECTS (docs/notes/0008: data/eval 27)."""

import sys
from pathlib import Path

import numpy as np
from skimage.color import rgb2gray
from skimage.feature import SIFT, match_descriptors

from polysense.core import dataset_format, frames
from polysense.core.exr_io import read_depth_exr
from polysense.core.image_io import load_image


def rigid_umeyama(a, b):
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)
    U, S, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def ransac(a, b, thr, rng, iters=500):
    best, bestT = 0, None
    n = len(a)
    if n < 3:
        return None, 0
    for _ in range(iters):
        s = rng.choice(n, 3, replace=False)
        R, t = rigid_umeyama(a[s], b[s])
        inl = np.linalg.norm(a @ R.T + t - b, axis=1) < thr
        if inl.sum() > best:
            best, bestT = inl.sum(), inl
    if bestT is None or best < 4:
        return None, best
    R, t = rigid_umeyama(a[bestT], b[bestT])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T, best


def lift(kp_rc, depth, K):
    r, c = kp_rc[:, 0], kp_rc[:, 1]
    ri, ci = (
        np.clip(np.round(r).astype(int), 0, depth.shape[0] - 1),
        np.clip(np.round(c).astype(int), 0, depth.shape[1] - 1),
    )
    z = depth[ri, ci]
    x = (c + 0.5 - K[0, 2]) / K[0, 0] * z  # pixel centres at +0.5 (core/frames.py)
    y = (r + 0.5 - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1), np.isfinite(z) & (z > 0)


rng = np.random.default_rng(0)
root = Path(sys.argv[1])
nobj = int(sys.argv[2])
res = []
for obj in dataset_format.list_objects(root)[:nobj]:
    cams, files = dataset_format.read_cameras(obj)
    ims, feats = [], []
    for v in range(len(cams)):
        rgb, _ = load_image(obj / files[v]["rgb"])
        ims.append(rgb)
    for v in range(len(cams)):
        sift = SIFT(upsampling=2, n_octaves=4, c_dog=0.01)
        try:
            sift.detect_and_extract(rgb2gray(ims[v]))
            feats.append((sift.keypoints, sift.descriptors))
        except RuntimeError:
            feats.append((np.zeros((0, 2)), np.zeros((0, 128), np.uint8)))
    for i in range(1, len(cams)):
        kp0, d0 = feats[0]
        kpi, di = feats[i]
        if len(kp0) < 3 or len(kpi) < 3:
            res.append((obj.name, i, 0, None))
            continue
        m = match_descriptors(d0, di, max_ratio=0.8, cross_check=True)
        d0m = read_depth_exr(obj / files[0]["depth"])
        dim = read_depth_exr(obj / files[i]["depth"])
        a, va = lift(kp0[m[:, 0]], d0m, cams[0].K_px)
        b, vb = lift(kpi[m[:, 1]], dim, cams[i].K_px)
        ok = va & vb
        T, ninl = ransac(b[ok], a[ok], 0.05, rng)  # cam0_from_cami
        gt = frames.invert_rigid(cams[0].world_from_cam) @ cams[i].world_from_cam
        if T is None:
            res.append((obj.name, i, len(m), None))
            continue
        dR = T[:3, :3] @ gt[:3, :3].T
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        res.append((obj.name, i, len(m), (ang, ninl)))
angs = [x[3][0] for x in res if x[3] is not None]
print(
    "pairs", len(res), "with pose", len(angs), "rot<10", sum(a < 10 for a in angs), "rot<20", sum(a < 20 for a in angs)
)
