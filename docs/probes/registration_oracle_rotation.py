"""Probe: what would a perfect relative *rotation* buy? Each view's registration hypotheses are replaced by the
ground-truth rotation of cam0_from_cam_i; the translation still comes from the predicted geometry (the
shipped centre estimate, then the registration's ICP + pattern search ("free"), or a translation-only grid
search scored by the same objective with the rotation held fixed ("fixed")). The poses then go through the
shipped fusion, either as registered poses (consistency filter, "filter") or as given poses (silhouette
carving, "carve"). Prints F@0.05 at 1 / 2 / 4 / 8 views and the share of multi-view runs whose mean
symmetry-blind registration error is below 0.03 / 0.05.
The "lookat" modes add the capture's look-at prior (the object centre on both optical axes, view 0's distance
from its median predicted depth + 0.264) and search only view i's distance (0.70-1.45 x view 0's, 1 % steps), by the silhouette term ("lookat") or with the residual
("lookat_comb").
"lookat_el" keeps only the two views' true elevations (not the rotation) and searches the azimuth difference
(5 deg) with the distance, scored by silhouette + residual.
"learned" uses no ground truth: relative_azimuth_classifier.py's top TOP_BINS azimuth bins (+-5 deg) and
its elevations (+-10 deg), then the same distance search.
Usage: free|fixed|lookat|lookat_comb|lookat_el filter|carve N_OBJECTS (data/eval);
       learned filter|carve N_OBJECTS CLASSIFIER.safetensors TOP_BINS [GATE] (views whose top azimuth
       probability is below GATE are left out)."""

import sys
import warnings

warnings.filterwarnings("ignore")
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from polysense.core import dataset_format, frames
from polysense.model.evaluation import evaluate as E
from polysense.model.reconstruction import reconstruct as R
from polysense.model.reconstruction import view_alignment as va

torch.set_num_threads(2)
mode, fusion, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
rec = R.Reconstructor(
    R.ReconstructConfig(checkpoint="model/checkpoints/polysense_small.safetensors", reference="first")
)
orig_reconstruct, orig_register = rec.reconstruct, va.register_view
state = {"R": [], "k": 0}
LOOKAT_OFFSET = 0.264  # object centre behind the median visible depth (orbit_distance_estimates.py, data/eval)


def hypotheses(src_centre, ref_centre, cfg):
    T = np.eye(4)
    T[:3, :3] = state["Rk"]
    T[:3, 3] = ref_centre - state["Rk"] @ src_centre
    return [T]


def register(src, ref, ref_visible, T_init, cfg, rng, sil=None):
    state["k"] += 1
    state["Rk"] = Rk = state["R"][state["k"]]
    ref_centre = ref.mean(0)
    src_centre = np.array([*src[:, :2].mean(0), np.median(src[:, 2]) + ref_centre[2] - np.median(ref_visible[:, 2])])
    T0 = hypotheses(src_centre, ref_centre, cfg)[0]
    if mode == "free":
        return orig_register(src, ref, ref_visible, T0, cfg, rng, sil)
    if mode == "learned":  # no oracle: the two-view classifier's top azimuth bins and elevations
        return lookat_learned_search(src, ref, ref_visible, cfg, rng, sil)
    if mode == "lookat_el":  # GT elevations of views 0 and i; the azimuth difference and view i's distance searched
        return lookat_elevation_search(src, ref, ref_visible, cfg, rng, sil)
    if mode.startswith("lookat"):  # both optical axes through the object centre: only view i's distance is free
        d0 = float(np.median(ref_visible[:, 2])) + LOOKAT_OFFSET
        few = src[rng.choice(len(src), min(150, len(src)), replace=False)]
        ref_few = ref[rng.choice(len(ref), min(400, len(ref)), replace=False)]
        tree, size = cKDTree(ref), float(np.sqrt(((ref - ref_centre) ** 2).sum(1).mean())) + 1e-9
        best = (np.inf, T0, 0.0)
        for d in d0 * np.arange(0.7, 1.451, 0.01):
            T = np.eye(4)
            T[:3, :3] = Rk
            T[:3, 3] = np.array([0, 0, d0]) - Rk @ np.array([0, 0, d])
            cost = va.silhouette_cost(T, few, ref_few, *sil)
            sc = cost + (va.trimmed_residual(few, tree, T, cfg.trim) / size if mode == "lookat_comb" else 0.0)
            if sc < best[0]:
                best = (sc, T, cost)
        return {
            "T": best[1],
            "method": "oracle rotation, look-at distance",
            "score": best[0],
            "residual": 0.0,
            "silhouette_cost": best[2],
            "network_score": 0.0,
            "network_residual": 0.0,
            "trusted": best[2] <= cfg.max_silhouette_cost,
        }
    size = float(np.sqrt(((ref - ref_centre) ** 2).sum(1).mean())) + 1e-9
    tree = cKDTree(ref)
    few = src[rng.choice(len(src), min(150, len(src)), replace=False)]
    ref_few = ref[rng.choice(len(ref), min(400, len(ref)), replace=False)]
    steps = np.arange(-0.3, 0.301, 0.05)
    best = (np.inf, T0, 0.0)
    for dx in steps:
        for dy in steps:
            for dz in steps:
                T = T0.copy()
                T[:3, 3] += (dx, dy, dz)
                cost = va.silhouette_cost(T, few, ref_few, *sil)
                sc = va.trimmed_residual(few, tree, T, cfg.trim) / size + cfg.silhouette_weight * cost
                if sc < best[0]:
                    best = (sc, T, cost)
    return {
        "T": best[1],
        "method": "oracle rotation, translation grid",
        "score": best[0],
        "residual": 0.0,
        "silhouette_cost": best[2],
        "network_score": 0.0,
        "network_residual": 0.0,
        "trusted": best[2] <= cfg.max_silhouette_cost,
    }


def world_from_cam_orbit(az, el, r):
    return frames.look_at_world_from_cam_cv(
        r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]), np.zeros(3)
    )


def batched_inside(P, T, K, mask):  # P [N,3] in the source frame, T [H,4,4] dst_from_src -> [H,N] bool
    q = np.einsum("hij,nj->hni", T[:, :3, :3], P) + T[:, None, :3, 3]
    z = q[..., 2]
    zz = np.where(z > 1e-9, z, 1.0)
    u = np.floor(K[0, 0] * q[..., 0] / zz + K[0, 2]).astype(np.int64)
    v = np.floor(K[1, 1] * q[..., 1] / zz + K[1, 2]).astype(np.int64)
    H, Wd = mask.shape
    ok = (z > 1e-9) & (u >= 0) & (u < Wd) & (v >= 0) & (v < H)
    out = np.zeros(z.shape, bool)
    out[ok] = mask[v[ok], u[ok]]
    return out


def lookat_learned_search(src, ref, ref_visible, cfg, rng, sil):
    logits, sin_el = state["pairs"][state["k"]]
    top = np.argsort(-logits)[:TOP_BINS]
    e0, ei = np.arcsin(np.clip(sin_el, -1, 1))
    rotations = []
    for b in top:
        for daz in np.radians(b * 15.0 + np.array([-5.0, 0.0, 5.0])):
            for de0 in np.radians([-10.0, 0.0, 10.0]):
                for dei in np.radians([-10.0, 0.0, 10.0]):
                    C0 = frames.invert_rigid(world_from_cam_orbit(0.0, e0 + de0, 1.0))
                    rotations.append((C0 @ world_from_cam_orbit(daz, ei + dei, 1.0))[:3, :3])
    rec = lookat_search(src, ref, ref_visible, cfg, rng, sil, rotations, "two-view classifier, look-at distance search")
    p = np.exp(logits - logits.max())
    p /= p.sum()
    rec["trusted"] = bool(rec["trusted"] and p.max() >= GATE)  # an unconfident view is left out
    return rec


def lookat_elevation_search(src, ref, ref_visible, cfg, rng, sil):
    e0, ei = state["el"][0], state["el"][state["k"]]
    C0 = frames.invert_rigid(world_from_cam_orbit(0.0, e0, 1.0))
    rotations = [(C0 @ world_from_cam_orbit(az, ei, 1.0))[:3, :3] for az in np.radians(np.arange(0, 360, 5.0))]
    return lookat_search(
        src, ref, ref_visible, cfg, rng, sil, rotations, "oracle elevations, look-at azimuth + distance search"
    )


def lookat_search(src, ref, ref_visible, cfg, rng, sil, rotations, method):
    K_i, K_0, m_i, m_0 = sil
    d0 = float(np.median(ref_visible[:, 2])) + LOOKAT_OFFSET
    few = src[rng.choice(len(src), min(150, len(src)), replace=False)]
    ref_few = ref[rng.choice(len(ref), min(400, len(ref)), replace=False)]
    tree, size = cKDTree(ref), float(np.sqrt(((ref - ref.mean(0)) ** 2).sum(1).mean())) + 1e-9
    hyp = []
    for Rk in rotations:
        for d in d0 * np.arange(0.7, 1.451, 0.01):
            T = np.eye(4)
            T[:3, :3] = Rk
            T[:3, 3] = np.array([0, 0, d0]) - Rk @ np.array([0, 0, d])
            hyp.append(T)
    hyp = np.array(hyp)
    cost = 0.5 * (
        (1 - batched_inside(ref_few, np.linalg.inv(hyp), K_i, m_i).mean(1))
        + (1 - batched_inside(few, hyp, K_0, m_0).mean(1))
    )
    moved = np.einsum("hij,nj->hni", hyp[:, :3, :3], few) + hyp[:, None, :3, 3]
    dist = tree.query(moved.reshape(-1, 3))[0].reshape(len(hyp), -1)
    sc = cost + np.sort(dist, 1)[:, : int(cfg.trim * dist.shape[1])].mean(1) / size
    j = int(np.argmin(sc))
    return {
        "T": hyp[j],
        "method": method,
        "score": float(sc[j]),
        "residual": 0.0,
        "silhouette_cost": float(cost[j]),
        "network_score": 0.0,
        "network_residual": 0.0,
        "trusted": bool(cost[j] <= cfg.max_silhouette_cost),
    }


def classify_pairs(imgs):
    """[(logits [24], sin elevations [2])] for the pairs (view 0, view k), k = 0..V-1 (entry 0 unused)."""
    from PIL import Image

    x = [np.asarray(Image.open(p).convert("RGBA").resize((64, 64), Image.BOX), np.float32) / 255.0 for p in imgs]
    x = [a[..., :3] * a[..., 3:] + 0.5 * (1 - a[..., 3:]) for a in x]
    batch = torch.from_numpy(np.stack([np.concatenate([x[0], xk], -1) for xk in x])).permute(0, 3, 1, 2) - 0.5
    with torch.no_grad():
        logits, sin_el = CLASSIFIER(batch.float())
    return list(zip(logits.numpy(), sin_el.numpy()))


va.register_view = register
if mode == "learned":
    sys.path.insert(0, str(Path(__file__).parent))
    from relative_azimuth_classifier import PairNet
    from safetensors.torch import load_file

    CLASSIFIER = PairNet()
    CLASSIFIER.load_state_dict(load_file(sys.argv[4]))
    CLASSIFIER.eval()
    TOP_BINS = int(sys.argv[5])
    GATE = float(sys.argv[6]) if len(sys.argv) > 6 else 0.0


def reconstruct(imgs, progress=None, cam0_from_cam=None):
    state["R"], state["k"] = [T[:3, :3] for T in cam0_from_cam], 0
    if mode == "learned" and len(imgs) > 1:
        state["pairs"] = classify_pairs(imgs)
    obj_dir = Path(imgs[0]).parent.parent
    cams, files = dataset_format.read_cameras(obj_dir)
    by_name = {Path(f["rgb"]).name: np.asarray(c.world_from_cam, np.float64) for c, f in zip(cams, files)}
    state["el"] = [
        float(np.arcsin(by_name[Path(p).name][2, 3] / np.linalg.norm(by_name[Path(p).name][:3, 3]))) for p in imgs
    ]
    r = orig_reconstruct(imgs, progress)  # registered with the oracle rotations
    if fusion == "carve" and len(imgs) > 1:
        r = orig_reconstruct(imgs, progress, r.cam0_from_cam)
    return r


rec.reconstruct = reconstruct
cfg = E.EvalConfig(dataset=Path("data/eval"), oracle_poses=True, reconstruct=E.ReconstructConfig(reference="first"))
recs = []
for d in E.held_out_objects(Path("data/eval"), "all", n):
    recs += E.evaluate_object(rec, d, (1, 2, 4, 8), cfg)
reg = np.array([r["camera"]["registration_error"] for r in recs if r["views"] > 1])
print(
    mode,
    fusion,
    "F@0.05",
    " ".join("%.3f" % np.mean([r["merged"]["fscore@0.05"] for r in recs if r["views"] == v]) for v in (1, 2, 4, 8)),
    "| mean reg error per object <0.03 %.2f <0.05 %.2f" % (np.mean(reg < 0.03), np.mean(reg < 0.05)),
)
