"""A tiny hand-made NOCS-format scene writer for the converter tests (independent of yopo.data.synthetic).

Objects are cuboids (unit-diagonal model extents ``e`` scaled by the metric diagonal ``s``) rendered
by z-buffered splatting of dense surface samples; it writes the official per-frame files
(color/mask/coord/depth/meta), the obj models and, for test splits, the NOCS result pickles.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from yopo.categories import CAMERA_INTRINSICS, NOCS_SYNSETS, NOCS, REAL_INTRINSICS, intrinsics_matrix
from yopo.geometry.rotations import rot_x, rot_y

W, H = 640, 480


@dataclass
class Obj:
    inst_id: int
    cls_id: int
    model: str
    extents: np.ndarray  # unit-diagonal
    s: float  # metric diagonal
    R: np.ndarray
    t: np.ndarray
    handle_visible: int = 1


def cuboid_obj_text(ext: np.ndarray) -> str:
    signs = [(a, b, c) for a in (1, -1) for b in (1, -1) for c in (1, -1)]
    lines = [f"v {a * ext[0] / 2:.6f} {b * ext[1] / 2:.6f} {c * ext[2] / 2:.6f}" for a, b, c in signs]
    lines.append("f 1 2 3")
    return "\n".join(lines) + "\n"


def surface_samples(ext: np.ndarray, n: int = 120) -> np.ndarray:
    g = np.linspace(-0.5, 0.5, n)
    a, b = np.meshgrid(g, g)
    a, b = a.ravel(), b.ravel()
    pts = []
    for ax in range(3):
        for sgn in (-0.5, 0.5):
            p = np.zeros((len(a), 3))
            o = [i for i in range(3) if i != ax]
            p[:, ax] = sgn
            p[:, o[0]] = a
            p[:, o[1]] = b
            pts.append(p)
    return np.concatenate(pts) * ext


def render(objs: list[Obj], K: np.ndarray, W: int = W, H: int = H):
    """Z-buffered splatting: points sorted far-to-near so the nearest write wins."""
    us, vs, zs, qs, ids = [], [], [], [], []
    for o in objs:
        q = surface_samples(o.extents)  # pose-frame (coord-frame) points, unit diagonal
        X = o.s * q @ o.R.T + o.t
        uv = X @ K.T
        us.append(np.round(uv[:, 0] / uv[:, 2]).astype(int))
        vs.append(np.round(uv[:, 1] / uv[:, 2]).astype(int))
        zs.append(X[:, 2])
        qs.append(q)
        ids.append(np.full(len(q), o.inst_id))
    u, v, z, q, ii = (np.concatenate(a) for a in (us, vs, zs, qs, ids))
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z, q, ii = u[ok], v[ok], z[ok], q[ok], ii[ok]
    order = np.argsort(-z, kind="stable")
    u, v, z, q, ii = u[order], v[order], z[order], q[order], ii[order]
    flat = v * W + u
    # keep the last (nearest) sample of each pixel
    _, last = np.unique(flat[::-1], return_index=True)
    sel = len(flat) - 1 - last
    mask = np.full(H * W, 255, np.uint8)
    coord = np.zeros((H * W, 3))
    depth = np.zeros(H * W, np.uint16)
    mask[flat[sel]] = ii[sel]
    coord[flat[sel]] = q[sel] + 0.5
    depth[flat[sel]] = np.round(z[sel] * 1000).astype(np.uint16)
    return mask.reshape(H, W), coord.reshape(H, W, 3), depth.reshape(H, W)


def mask_box_yxyx(mask: np.ndarray, inst: int) -> np.ndarray:
    ys, xs = np.nonzero(mask == inst)
    return np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], dtype=np.int32)


def write_frame(root: Path, flavour: str, split: str, scene: str, frame: str, objs: list[Obj],
                distractor: bool = True) -> dict:
    K = intrinsics_matrix(*(REAL_INTRINSICS if flavour == "real" else CAMERA_INTRINSICS))
    sub = f"Real/{split}" if flavour == "real" else f"CAMERA/{'train' if split == 'train' else 'val'}"
    d = root / sub / scene
    d.mkdir(parents=True, exist_ok=True)
    mask, coord, depth = render(objs, K)
    base = d / frame
    rng = np.random.default_rng(abs(hash((scene, frame))) % 2**32)
    color = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(f"{base}_color.png", color)
    cv2.imwrite(f"{base}_mask.png", np.stack([mask, mask, mask], -1))
    bgr = np.stack([(1 - coord[..., 2]) * 255, coord[..., 1] * 255, coord[..., 0] * 255], -1)
    bgr = np.where((mask == 255)[..., None], 0, np.round(bgr)).astype(np.uint8)
    cv2.imwrite(f"{base}_coord.png", bgr)
    if flavour == "real":
        cv2.imwrite(f"{base}_depth.png", depth)
    else:
        cv2.imwrite(f"{base}_depth.png", np.stack([np.zeros_like(depth, np.uint8), (depth // 256).astype(np.uint8),
                                                   (depth % 256).astype(np.uint8)], -1))
    lines = []
    for o in objs:
        if flavour == "real":
            lines.append(f"{o.inst_id} {o.cls_id} {o.model}")
        else:
            lines.append(f"{o.inst_id} {o.cls_id} {NOCS_SYNSETS[NOCS.class_name(o.cls_id)]} {o.model}")
    if distractor:
        n = max(o.inst_id for o in objs) + 1
        lines.append(f"{n} 0 {'02954340 capmodel' if flavour == 'camera' else 'distractor_norm'}")
    (Path(f"{base}_meta.txt")).write_text("\n".join(lines) + "\n")
    # models
    for o in objs:
        if flavour == "real":
            md = root / "obj_models" / f"real_{split}"
            md.mkdir(parents=True, exist_ok=True)
            (md / f"{o.model}.obj").write_text(cuboid_obj_text(o.extents))
            np.savetxt(md / f"{o.model}.txt", o.extents * o.s)
        else:
            md = root / "obj_models" / ("train" if split == "train" else "val") / NOCS_SYNSETS[NOCS.class_name(o.cls_id)] / o.model
            md.mkdir(parents=True, exist_ok=True)
            (md / "model.obj").write_text(cuboid_obj_text(o.extents * np.array([1, 1, -1])))
    if split == "test":
        vis = [o for o in objs if (mask == o.inst_id).any()]
        RTs = []
        for o in vis:
            M = np.eye(4)
            M[:3, :3] = o.s * o.R
            M[:3, 3] = o.t
            RTs.append(M)
        pk = {"gt_class_ids": np.array([o.cls_id for o in vis]),
              "gt_bboxes": np.stack([mask_box_yxyx(mask, o.inst_id) for o in vis]),
              "gt_RTs": np.stack(RTs), "gt_scales": np.stack([o.extents for o in vis]),
              "gt_handle_visibility": np.array([o.handle_visible for o in vis])}
        rd = root / "results" / "nocs_results" / ("real_test" if flavour == "real" else "val")
        rd.mkdir(parents=True, exist_ok=True)
        prefix = "results_test" if flavour == "real" else "results_val"
        with open(rd / f"{prefix}_{scene}_{frame}.pkl", "wb") as fh:
            pickle.dump(pk, fh, protocol=2)
    return {"mask": mask, "K": K}


def random_objs(rng: np.random.Generator, flavour: str, n: int = 3, tag: str = "") -> list[Obj]:
    objs = []
    xs = np.linspace(-0.18, 0.18, n)
    for k in range(n):
        cls = int(rng.integers(1, 7))
        e = rng.uniform(0.4, 1.0, 3)
        e /= np.linalg.norm(e)
        s = float(rng.uniform(0.12, 0.25))
        R = rot_y(rng.uniform(-np.pi, np.pi)) @ rot_x(rng.uniform(0.3, 0.9))
        t = np.array([xs[k], rng.uniform(-0.05, 0.05), rng.uniform(0.7, 0.9)])
        model = f"model{cls}_{tag}{k}_norm" if flavour == "real" else f"{cls}{tag}{k}abcdef{int(rng.integers(1e6))}"
        objs.append(Obj(k + 1, cls, model, e, s, R, t, int(rng.integers(0, 2))))
    return objs


def make_split(root: Path, flavour: str, split: str, n_frames: int = 3, seed: int = 0) -> dict[str, list[Obj]]:
    rng = np.random.default_rng(seed)
    gt = {}
    for f in range(n_frames):
        objs = random_objs(rng, flavour, tag=f"f{f}s{seed}")
        scene = "scene_1" if flavour == "real" else "00000"
        frame = f"{f:04d}"
        write_frame(root, flavour, split, scene, frame, objs)
        sub = f"Real/{split}" if flavour == "real" else f"CAMERA/{'train' if split == 'train' else 'val'}"
        gt[f"{sub}/{scene}/{frame}"] = objs
    return gt
