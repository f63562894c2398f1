"""Synthetic NOCS-format dataset: procedural category meshes, a z-buffered rasteriser, NOCS writers.

The generator writes scenes in exactly the layout and encodings of the official
NOCS downloads (``shared/reference/nocs_protocol.md`` §1-§2), in a REAL-like and
a CAMERA-like flavour, so every downstream tool (our converters, SPD-style
preprocessing, the evaluators) can run on it without any real data.

Conventions (one place, used everywhere below):

* Camera frame: OpenCV (x right, y down, z forward, metres); pixel (u, v) has
  its centre at integer coordinates (``yopo.geometry.camera``).
* Object frame: NOCS canonical, y up, origin at the centre of the tight
  bounding box. Bottle, bowl and can are solids of revolution about y; the mug
  body is a solid of revolution about a y-parallel axis on the -x side and its
  handle points along +x (SPD ``shape_data.py`` re-centres mugs assuming exactly
  this: body spanning z, handle towards +x).
* Pose: x_cam = R x_obj + t; ``size`` = metric tight-bbox extents (lx, ly, lz)
  in metres; ``scale`` s = ||size|| (the bbox diagonal).
* NOCS coordinate of a surface point: c = x_obj / s + 0.5, so the model fits in
  a box of diagonal 1 centred at (0.5, 0.5, 0.5).
* Ground-truth pickles: ``gt_RTs`` = [[sR, t], [0, 0, 0, 1]], ``gt_scales`` =
  size / s (normalised extents, norm 1), ``gt_bboxes`` = [y1, x1, y2, x2] from
  the mask with x2, y2 exclusive (NOCS ``extract_bboxes``).

File encodings (OpenCV channel order, i.e. what ``cv2.imread`` returns):

* ``_color.png``: 8-bit BGR.
* ``_mask.png``: 3 equal channels (loaders read channel 2); instance id 1..N,
  255 background. Distractors are in the mask with their own ids.
* ``_coord.png``: channel 2 = round(255 c_x), 1 = round(255 c_y),
  0 = round(255 (1 - c_z)); decoders reorder to RGB, divide by 255 and set
  z = 1 - z (the "z flip"). Background and distractors are 0.
* ``_depth.png``: REAL flavour uint16 millimetres (objects, table and wall);
  CAMERA flavour 3 x uint8 with depth_mm = 256 * ch1 + ch2 and ch0 = 0, holding
  only the foreground objects (background 0), as in CAMERA25.
* ``_meta.txt``: one line per object placed in the scene (visible or not), line k
  is instance k: REAL ``inst_id cls_id model_name``, CAMERA
  ``inst_id cls_id synset_id model_id``; ``cls_id`` 0 marks a distractor.

Model files (``obj_models/``):

* REAL flavour: ``real_{train,test}/{name}.obj`` with ``name`` ending in
  ``_norm``, vertices in **metres** in the NOCS frame (bbox-centred), and
  ``{name}.txt`` with the metric tight-bbox extents ``lx ly lz``. The official
  ``*_norm.obj`` are metric too: SPD ``shape_data.py`` divides their sampled
  points by ||txt|| to normalise them, and hughw19 (NOCS#5) says the txt
  extents "can also be computed directly from the norm.obj".
* CAMERA flavour: ``{train,val}/{synset}/{model_id}/model.obj`` normalised to
  bbox diagonal 1 and stored with z negated, as ShapeNet models are relative to
  the NOCS map (SPD and NOCS flip z back when loading CAMERA models), plus
  ``bbox.txt`` (row 0 max, row 1 min of the stored vertices).

Determinism: every scene is drawn from ``SeedSequence([seed, flavour, split,
scene])`` and every model from its own sequence, so any subset of scenes can be
(re)generated independently with identical bytes.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import cv2
import numpy as np

from ..categories import NOCS, NOCS_SYNSETS, dataset_intrinsics
from ..geometry.axis_rotations import rot_x, rot_y, rot_z
from ..io import ConfigError, atomic_write, clean_stale_temps, make_temp_dir, write_json_atomic, write_text_atomic

FLAVOURS = ("real", "camera")
SPLITS = ("train", "test")

# Official folder names per flavour and split (nocs_protocol.md §1).
_IMAGE_ROOT = {("real", "train"): "Real/train", ("real", "test"): "Real/test",
               ("camera", "train"): "CAMERA/train", ("camera", "test"): "CAMERA/val"}
_MODEL_ROOT = {("real", "train"): "obj_models/real_train", ("real", "test"): "obj_models/real_test",
               ("camera", "train"): "obj_models/train", ("camera", "test"): "obj_models/val"}
_GTS_ROOT = {("real", "test"): "gts/real_test", ("camera", "test"): "gts/val"}
_NOCS_RESULTS_ROOT = {("real", "test"): "results/nocs_results/real_test",
                      ("camera", "test"): "results/nocs_results/val"}

# Frames per CAMERA folder, as in CAMERA25 (SPD/NOCS list CAMERA images as 10 x number of folders and
# skip the files that are missing). The last folder holds fewer when the image count is not a multiple
# of 10; its frames are the first ones of the full 10-frame scene.
CAMERA_FRAMES_PER_FOLDER = 10

# Distractor kinds (class 0) and the CAMERA distractor synsets they are filed under
# (02954340 cap, 02992529 phone, 03211117 monitor, 00000000 other; nocs_protocol.md §1).
DISTRACTOR_SYNSETS = {"box": "02992529", "dome": "02954340", "panel": "03211117", "ball": "00000000"}

# Face part labels of the procedural meshes.
PART_BODY, PART_HANDLE, PART_ACCENT, PART_DARK, PART_LABEL = 0, 1, 2, 3, 4

_FLAVOUR_ID = {"real": 1, "camera": 2}
_SPLIT_ID = {"train": 1, "test": 2}
# Offset of the test-split model indices so that REAL train and test model names differ (the official
# REAL train and test objects are different physical objects). This holds while models_per_class <= 1000;
# beyond that names can repeat across splits, which is harmless as each split has its own obj_models folder.
_TEST_MODEL_INDEX_OFFSET = 1000


# ============================================================================ options


@dataclass(frozen=True)
class SceneOptions:
    """Knobs of scene sampling and rendering (``params.yaml: data.synthetic``).

    Attributes:
        min_objects, max_objects: number of NOCS-category objects per scene (inclusive).
        max_distractors: up to this many class-0 distractor objects per scene.
        frames_per_scene: views of one arrangement in a REAL-like scene folder (no effect on the
            CAMERA flavour, whose folders hold ``CAMERA_FRAMES_PER_FOLDER`` = 10 frames, the last
            folder fewer when the image count is not a multiple of 10).
        models_per_class: size of the model pool per category and split.
        camera_distance: (min, max) metres from the camera to the look-at point on the table.
        camera_elevation_deg: (min, max) angle of the viewing ray above the table plane.
        azimuth_sweep_deg: half-range of the camera azimuth around a scene's base azimuth.
        handle_hidden_prob: probability that a mug is turned with its handle away from the camera.
        handle_visible_min_fraction: a mug's handle counts as visible when at least this
            fraction of its unoccluded silhouette is visible in the frame.
        depth_noise_mm: std (mm) of Gaussian noise added to the REAL-flavour ``_depth.png`` (0: exact).
            CAMERA-flavour depth files stay exact whatever the value: they store the rendered
            foreground depth, as CAMERA25 (rendered, not measured by a sensor) does. In memory the
            noise goes into ``RenderedFrame.depth`` of both flavours, never into ``depth_foreground``.
        color_noise_max: maximum std of Gaussian pixel noise in the colour image (8-bit units).
        png_compression: cv2 PNG compression level 0-9 (1 is fast, files slightly larger).
    """

    min_objects: int = 1
    max_objects: int = 6
    max_distractors: int = 2
    frames_per_scene: int = 10
    models_per_class: int = 8
    camera_distance: tuple[float, float] = (0.3, 1.5)
    camera_elevation_deg: tuple[float, float] = (20.0, 70.0)
    azimuth_sweep_deg: float = 35.0
    handle_hidden_prob: float = 0.3
    handle_visible_min_fraction: float = 0.1
    depth_noise_mm: float = 0.0
    color_noise_max: float = 3.0
    png_compression: int = 1

    def __post_init__(self) -> None:
        def bad(name: str, value: Any, allowed: str) -> None:
            raise ConfigError(f"data.synthetic.{name}: {value!r} is not allowed; {allowed}")

        if not 1 <= self.min_objects <= self.max_objects:
            bad("min_objects", self.min_objects, f"need 1 <= min_objects <= max_objects ({self.max_objects})")
        if self.max_objects > 12:
            bad("max_objects", self.max_objects, "at most 12")
        if self.max_distractors < 0:
            bad("max_distractors", self.max_distractors, "must be >= 0")
        if self.max_objects + self.max_distractors > 18:  # NOCS process_data asserts < 20 mask values
            bad("max_distractors", self.max_distractors, "max_objects + max_distractors must be <= 18")
        if self.frames_per_scene < 1:
            bad("frames_per_scene", self.frames_per_scene, "must be >= 1")
        if self.models_per_class < 1:
            bad("models_per_class", self.models_per_class, "must be >= 1")
        lo, hi = self.camera_distance
        if not 0.1 <= lo <= hi:
            bad("camera_distance", self.camera_distance, "need 0.1 <= min <= max (metres)")
        lo, hi = self.camera_elevation_deg
        if not 5.0 <= lo <= hi <= 89.0:
            bad("camera_elevation_deg", self.camera_elevation_deg, "need 5 <= min <= max <= 89 (degrees)")
        if not 0.0 <= self.handle_hidden_prob <= 1.0:
            bad("handle_hidden_prob", self.handle_hidden_prob, "must be in [0, 1]")
        if not 0.0 < self.handle_visible_min_fraction <= 1.0:
            bad("handle_visible_min_fraction", self.handle_visible_min_fraction, "must be in (0, 1]")
        if self.depth_noise_mm < 0 or self.color_noise_max < 0:
            bad("depth_noise_mm/color_noise_max", (self.depth_noise_mm, self.color_noise_max), "must be >= 0")
        if not 0 <= self.png_compression <= 9:
            bad("png_compression", self.png_compression, "must be in 0..9")

    @classmethod
    def from_mapping(cls, options: Mapping[str, Any]) -> "SceneOptions":
        """Build from keyword options (e.g. the ``data.synthetic`` params section; unknown keys ignored)."""
        kwargs = {}
        for name in cls.__dataclass_fields__:
            if name in options and options[name] is not None:
                value = options[name]
                if name in ("camera_distance", "camera_elevation_deg"):
                    value = tuple(float(v) for v in value)
                kwargs[name] = value
        return cls(**kwargs)


# ============================================================================ meshes


@dataclass
class Mesh:
    """A closed triangle mesh with outward (counter-clockwise seen from outside) faces.

    ``parts`` labels each face (``PART_*``) so that colours and the mug handle can be told apart.
    """

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    parts: np.ndarray  # (F,) int8

    @staticmethod
    def concat(meshes: Sequence["Mesh"]) -> "Mesh":
        verts, faces, parts, offset = [], [], [], 0
        for m in meshes:
            verts.append(m.vertices)
            faces.append(m.faces + offset)
            parts.append(m.parts)
            offset += len(m.vertices)
        return Mesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(parts))

    def transformed(self, R: np.ndarray, t: np.ndarray | Sequence[float] = (0.0, 0.0, 0.0)) -> "Mesh":
        return Mesh(self.vertices @ np.asarray(R).T + np.asarray(t, dtype=np.float64), self.faces.copy(), self.parts.copy())

    def signed_volume(self) -> float:
        v = self.vertices[self.faces]
        return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def _drop_degenerate(vertices: np.ndarray, faces: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    v = vertices[faces]
    area2 = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return faces[area2 > eps]


def _oriented(mesh: Mesh) -> Mesh:
    """Flip all faces if the (closed, consistently wound) mesh has negative signed volume."""
    if mesh.signed_volume() < 0:
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1].copy(), mesh.parts)
    return mesh


def _ring_mesh(rings: np.ndarray, part: int | np.ndarray) -> Mesh:
    """Close a (P, S, 3) stack of vertex rings into a tube surface; end rings may be poles.

    Consecutive rings are joined by quads; rings collapsed to one point give fans
    (their degenerate triangles are dropped). The result is oriented outward.
    """
    P, S, _ = rings.shape
    idx = np.arange(P * S).reshape(P, S)
    a = idx[:-1, :]
    b = idx[:-1, np.r_[1:S, 0]]
    c = idx[1:, np.r_[1:S, 0]]
    d = idx[1:, :]
    tri = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    band = np.concatenate([np.repeat(np.arange(P - 1), S), np.repeat(np.arange(P - 1), S)])
    verts = rings.reshape(-1, 3)
    v = verts[tri]
    area2 = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    keep = area2 > 1e-14
    tri, band = tri[keep], band[keep]
    parts = np.full(len(tri), part, dtype=np.int8) if np.isscalar(part) else np.asarray(part, np.int8)[band]
    return _oriented(Mesh(verts, tri.astype(np.int64), parts))


def lathe(radius: Sequence[float], height: Sequence[float], segments: int, part: int | Sequence[int] = PART_BODY) -> Mesh:
    """Solid of revolution about the y axis of the profile (r_i, y_i); r = 0 at both ends closes it.

    ``part`` is one label or one label per profile band (len(radius) - 1).
    """
    r = np.asarray(radius, dtype=np.float64)
    y = np.asarray(height, dtype=np.float64)
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    rings = np.stack([r[:, None] * np.cos(phi)[None], np.broadcast_to(y[:, None], (len(r), segments)),
                      r[:, None] * np.sin(phi)[None]], -1)
    return _ring_mesh(rings, part if np.isscalar(part) else np.asarray(part))


def box(size: Sequence[float], center: Sequence[float] = (0.0, 0.0, 0.0), part: int = PART_BODY) -> Mesh:
    """Axis-aligned box of extents ``size`` centred at ``center`` (12 outward triangles)."""
    sx, sy, sz = (0.5 * float(s) for s in size)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], dtype=np.float64)
    v += np.asarray(center, dtype=np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads], dtype=np.int64)
    return _oriented(Mesh(v, f, np.full(len(f), part, dtype=np.int8)))


def sweep_tube(path: np.ndarray, radii: np.ndarray, binormal: Sequence[float], segments: int, part: int) -> Mesh:
    """Closed tube of circular cross-section (radius per path point) along a planar ``path`` (P, 3).

    ``binormal`` is the normal of the path's plane; both ends are capped by poles.
    """
    path = np.asarray(path, dtype=np.float64)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    b = np.broadcast_to(np.asarray(binormal, dtype=np.float64), path.shape)
    normal = np.cross(b, tangent)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = (np.cos(phi)[None, :, None] * normal[:, None, :] + np.sin(phi)[None, :, None] * b[:, None, :])
    rings = path[:, None, :] + radii[:, None, None] * ring
    rings = np.concatenate([np.repeat(path[:1, None], segments, 1), rings, np.repeat(path[-1:, None], segments, 1)])
    return _ring_mesh(rings, part)


# ---------------------------------------------------------------------------- categories


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def make_bottle(rng: np.random.Generator, segments: int = 28) -> Mesh:
    """Bottle: body, shoulder, neck and cap; about 7 x 20 x 7 cm, symmetric about y."""
    H = _u(rng, 0.16, 0.26)
    R = _u(rng, 0.026, 0.042)
    rn = _u(rng, 0.010, 0.016)
    cap_h = _u(rng, 0.015, 0.025)
    hs = _u(rng, 0.50, 0.68) * H
    hn = _u(rng, 0.74, 0.84) * H
    s = np.linspace(0.0, 1.0, 6)[1:-1]
    shoulder_r = rn + (R - rn) * np.cos(0.5 * np.pi * s) ** _u(rng, 0.6, 1.6)
    shoulder_y = hs + (hn - hs) * s
    rc = rn * _u(rng, 1.08, 1.25)
    l0, l1 = sorted(_u(rng, 0.1, 0.95) * hs for _ in range(2))  # label band on the body (may be thin)
    r = [0.0, 0.9 * R, R, R, R, R, *shoulder_r, rn, rn, rc, rc, 0.0]
    y = [0.0, 0.0, 0.008, max(l0, 0.009), max(l1, 0.0095), hs, *shoulder_y, hn, H - cap_h, H - cap_h, H, H]
    parts = ([PART_BODY, PART_BODY, PART_BODY, PART_LABEL, PART_BODY] + [PART_BODY] * (len(shoulder_r) + 2)
             + [PART_ACCENT, PART_ACCENT, PART_ACCENT])
    return lathe(r, y, segments, parts)


def make_can(rng: np.random.Generator, segments: int = 28) -> Mesh:
    """Drink can: cylinder with bevelled rims and a recessed lid; about 7 x 12 x 7 cm."""
    H = _u(rng, 0.095, 0.135)
    R = _u(rng, 0.026, 0.036)
    bev = _u(rng, 0.006, 0.012)
    l0, l1 = np.sort(rng.uniform(0.0, 1.0, 2))  # a printed label band on the side
    yl0, yl1 = bev + (H - 2 * bev) * l0, min(bev + (H - 2 * bev) * max(l1, l0 + 0.01), H - bev)
    r = [0.0, 0.82 * R, R, R, R, R, 0.86 * R, 0.86 * R, 0.80 * R, 0.0]
    y = [0.0, 0.0, bev, yl0, yl1, H - bev, H, H, H - 0.004, H - 0.004]
    parts = [PART_ACCENT, PART_ACCENT, PART_BODY, PART_LABEL, PART_BODY, PART_ACCENT, PART_ACCENT, PART_ACCENT,
             PART_ACCENT]
    return lathe(r, y, segments, parts)


def make_bowl(rng: np.random.Generator, segments: int = 32) -> Mesh:
    """Bowl: rounded thin shell on a foot ring; about 15 x 7 x 15 cm."""
    R = _u(rng, 0.06, 0.09)
    h = _u(rng, 0.045, 0.08)
    t = _u(rng, 0.004, 0.007)
    rf = _u(rng, 0.35, 0.5) * R
    s = np.linspace(0.0, 1.0, 9)
    ro = rf + (R - rf) * np.sin(0.5 * np.pi * s)
    yo = h * (1.0 - np.cos(0.5 * np.pi * s)) ** _u(rng, 0.8, 1.2)
    ri = np.maximum(ro - t, 0.0)[::-1]
    yi = np.maximum(yo + t, t)[::-1]
    r = [0.0, *ro, *ri[:-1], 0.0]
    y = [0.0, *yo, *yi[:-1], t]
    parts = [PART_BODY] * (len(r) - 1)
    return lathe(r, y, segments, parts)


def make_mug(rng: np.random.Generator, segments: int = 28) -> Mesh:
    """Mug: hollow cylinder on the -x side, handle along +x in the xy plane; about 12 x 9 x 9 cm."""
    R = _u(rng, 0.035, 0.048)
    H = _u(rng, 0.075, 0.11)
    t = _u(rng, 0.0035, 0.005)
    r = [0.0, 0.93 * R, R, R, R - t, R - t, 0.0]
    y = [0.0, 0.0, 0.004, H, H, 0.006, 0.006]
    body = lathe(r, y, segments, PART_BODY)
    a = _u(rng, 0.022, 0.036)  # how far the handle sticks out
    b = _u(rng, 0.28, 0.40) * H  # half its height
    rt = _u(rng, 0.0045, 0.007)
    inset = 0.0015  # the ends stop inside the wall (between R - t and R)
    theta = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 13)
    path = np.stack([R - inset + a * np.cos(theta), 0.5 * H + b * np.sin(theta), np.zeros_like(theta)], -1)
    radii = rt * (0.7 + 0.3 * np.cos(theta) ** 0.5)
    radii = np.minimum(radii, 0.5 * b)
    handle = sweep_tube(path, radii, (0.0, 0.0, 1.0), 10, PART_HANDLE)
    return Mesh.concat([body, handle])


def make_laptop(rng: np.random.Generator) -> Mesh:
    """Open laptop: base slab with keyboard and a screen hinged at the back (-z); about 30 x 22 x 25 cm."""
    W = _u(rng, 0.27, 0.36)
    D = _u(rng, 0.19, 0.25)
    tb = _u(rng, 0.012, 0.02)
    ts = _u(rng, 0.006, 0.01)
    Ds = D * _u(rng, 0.9, 0.98)
    beta = math.radians(_u(rng, 95.0, 130.0))  # opening angle between base and screen
    base = box((W, tb, D), (0.0, 0.5 * tb, 0.0), PART_BODY)
    keyboard = box((0.85 * W, 0.002, 0.45 * D), (0.0, tb + 0.0005, 0.12 * D), PART_DARK)
    # Screen: a slab lying on the base towards +z, rotated about the hinge line (x axis at back top edge).
    screen = Mesh.concat([box((W, ts, Ds), (0.0, 0.5 * ts, 0.5 * Ds), PART_BODY),
                          box((0.9 * W, 0.002, 0.85 * Ds), (0.0, -0.0005, 0.5 * Ds), PART_DARK)])
    # rot_x(-beta) turns +z towards +y; beta > 90 deg leans the screen back.
    screen = screen.transformed(rot_x(-beta), (0.0, tb, -0.5 * D))
    return Mesh.concat([base, keyboard, screen])


def make_camera(rng: np.random.Generator, segments: int = 24) -> Mesh:
    """Compact camera: body box, lens barrel along +z, grip and top controls; about 12 x 8 x 7 cm."""
    W = _u(rng, 0.10, 0.14)
    Hc = _u(rng, 0.06, 0.085)
    Dc = _u(rng, 0.03, 0.045)
    rl = _u(rng, 0.018, 0.03)
    ll = _u(rng, 0.02, 0.045)
    lens_x = _u(rng, -0.12, 0.12) * W
    body = box((W, Hc, Dc), (0.0, 0.0, 0.0), PART_BODY)
    lr = [0.0, rl, rl, 0.92 * rl, 0.75 * rl, 0.0]
    ly = [0.0, 0.0, 0.8 * ll, ll, ll, ll]
    lens = lathe(lr, ly, segments, [PART_ACCENT, PART_ACCENT, PART_ACCENT, PART_DARK, PART_DARK])
    lens = lens.transformed(rot_x(0.5 * np.pi), (lens_x, -0.05 * Hc, 0.5 * Dc - 0.002))
    grip_w = _u(rng, 0.015, 0.025)
    grip = box((grip_w, 0.8 * Hc, _u(rng, 0.008, 0.016)), (-0.5 * W + 0.6 * grip_w, -0.05 * Hc, 0.5 * Dc), PART_ACCENT)
    hump = box((_u(rng, 0.2, 0.35) * W, _u(rng, 0.008, 0.015), 0.7 * Dc), (_u(rng, -0.2, 0.2) * W, 0.5 * Hc, 0.0), PART_BODY)
    btn = lathe([0.0, 0.005, 0.005, 0.0], [0.0, 0.0, 0.006, 0.006], 12, PART_DARK)
    btn = btn.transformed(np.eye(3), (0.3 * W, 0.5 * Hc - 0.001, 0.0))
    return Mesh.concat([body, lens, grip, hump, btn])


def make_distractor(rng: np.random.Generator, kind: str) -> Mesh:
    """Class-0 clutter: a phone-like box, a dome (cap), a standing panel (monitor) or a ball."""
    if kind == "box":
        return box((_u(rng, 0.06, 0.09), _u(rng, 0.008, 0.03), _u(rng, 0.12, 0.17)), (0, 0, 0), PART_BODY)
    if kind == "dome":
        R = _u(rng, 0.05, 0.09)
        s = np.linspace(0.0, 0.5 * np.pi, 7)
        return lathe([0.0, *(R * np.cos(s))], [0.0, *(R * _u(rng, 0.5, 0.9) * np.sin(s))], 24, PART_BODY)
    if kind == "panel":
        w, h = _u(rng, 0.15, 0.3), _u(rng, 0.12, 0.22)
        panel = box((w, h, 0.02), (0.0, 0.5 * h + 0.03, 0.0), PART_BODY)
        stand = box((0.25 * w, 0.03, 0.12), (0.0, 0.015, 0.0), PART_ACCENT)
        return Mesh.concat([panel, stand])
    if kind == "ball":
        R = _u(rng, 0.03, 0.07)
        s = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 11)
        return lathe(R * np.cos(s), R * np.sin(s), 20, PART_BODY)
    raise ValueError(f"unknown distractor kind {kind!r}; valid: {', '.join(DISTRACTOR_SYNSETS)}")


_CATEGORY_BUILDERS: dict[str, Callable[[np.random.Generator], Mesh]] = {
    "bottle": make_bottle, "bowl": make_bowl, "camera": make_camera,
    "can": make_can, "laptop": make_laptop, "mug": make_mug,
}


# ---------------------------------------------------------------------------- models


@dataclass
class Model:
    """One object model: a bbox-centred metric mesh in the NOCS frame plus its colours.

    Attributes:
        name: REAL-style name (``mug_synth_0003_norm``) or CAMERA model id (32 hex digits).
        class_id: NOCS class id 1..6, or 0 for a distractor.
        synset: ShapeNet synset id used by the CAMERA layout.
        mesh: metric mesh (metres) whose tight bbox is centred at the origin.
        size: metric tight-bbox extents (lx, ly, lz).
        part_colors: (5, 3) RGB albedo in [0, 1] per ``PART_*``.
        shininess: specular exponent (0 disables highlights).
    """

    name: str
    class_id: int
    synset: str
    mesh: Mesh
    size: np.ndarray
    part_colors: np.ndarray
    shininess: float

    @property
    def scale(self) -> float:
        """Bbox diagonal s = ||size|| (metres): NOCS coordinates are x / s + 0.5."""
        return float(np.linalg.norm(self.size))

    @property
    def class_name(self) -> str:
        return NOCS.class_name(self.class_id) if self.class_id > 0 else "distractor"


def _random_color(rng: np.random.Generator, saturation: tuple[float, float] = (0.2, 0.9),
                  value: tuple[float, float] = (0.25, 0.95)) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), int(255 * _u(rng, *saturation)), int(255 * _u(rng, *value))]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def _model_rng(seed: int, flavour: str, split: str, key: str, index: int) -> np.random.Generator:
    digest = hashlib.sha256(f"{key}".encode()).digest()
    words = [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4)]
    return np.random.default_rng(np.random.SeedSequence([int(seed), 7, _FLAVOUR_ID[flavour], _SPLIT_ID[split], index, *words]))


def model_name(flavour: str, split: str, kind: str, index: int, seed: int = 0) -> str:
    """File name of a model: REAL ``{kind}_synth_{NNNN}_norm``, CAMERA a 32-hex-digit id."""
    idx = index + (_TEST_MODEL_INDEX_OFFSET if split == "test" else 0)
    if flavour == "real":
        prefix = kind if kind in NOCS.classes else f"distractor_{kind}"
        return f"{prefix}_synth_{idx:04d}_norm"
    return hashlib.md5(f"yopo-synth-{seed}-{flavour}-{split}-{kind}-{idx}".encode()).hexdigest()


def build_model(seed: int, flavour: str, split: str, kind: str, index: int) -> Model:
    """Deterministic model ``index`` of category (or distractor kind) ``kind`` for a flavour and split."""
    rng = _model_rng(seed, flavour, split, kind, index)
    if kind in _CATEGORY_BUILDERS:
        mesh = _CATEGORY_BUILDERS[kind](rng)
        class_id, synset = NOCS.class_id(kind), NOCS_SYNSETS[kind]
    else:
        mesh = make_distractor(rng, kind)
        class_id, synset = 0, DISTRACTOR_SYNSETS[kind]
    lo, hi = mesh.bbox()
    mesh = mesh.transformed(np.eye(3), -0.5 * (lo + hi))
    size = hi - lo
    colors = np.stack([_random_color(rng), _random_color(rng), _random_color(rng, value=(0.4, 1.0)),
                       _random_color(rng, value=(0.05, 0.2)), _random_color(rng, value=(0.5, 1.0))])
    shininess = float(rng.choice([0.0, 8.0, 32.0, 96.0]))
    return Model(model_name(flavour, split, kind, index, seed), class_id, synset, mesh, size, colors, shininess)


class ModelPool:
    """Lazily built, cached models of one flavour and split."""

    def __init__(self, seed: int, flavour: str, split: str, models_per_class: int) -> None:
        self.seed, self.flavour, self.split, self.models_per_class = int(seed), flavour, split, int(models_per_class)
        self._cache: dict[tuple[str, int], Model] = {}
        self.written: set[str] = set()  # model names already written by this run

    def get(self, kind: str, index: int) -> Model:
        key = (kind, int(index))
        if key not in self._cache:
            self._cache[key] = build_model(self.seed, self.flavour, self.split, kind, int(index))
        return self._cache[key]

    def used(self) -> list[Model]:
        return [self._cache[k] for k in sorted(self._cache)]


# ============================================================================ scenes


@dataclass
class PlacedObject:
    """A model standing on the table: world pose of its bbox centre (world y up, table y = 0)."""

    inst_id: int
    model: Model
    R_world: np.ndarray
    t_world: np.ndarray


@dataclass
class SceneLayout:
    """One arrangement of objects on a table, seen from ``len(cameras)`` viewpoints."""

    objects: list[PlacedObject]
    cameras: list[tuple[np.ndarray, np.ndarray]]  # (R_cw, t_cw): x_cam = R_cw x_world + t_cw
    table_color: np.ndarray
    table_color2: np.ndarray
    table_pattern: int
    table_freq: float
    wall_color: np.ndarray
    wall_normal: np.ndarray  # unit, horizontal, facing the cameras
    wall_offset: float  # wall plane: wall_normal . x = wall_offset
    light_dir_world: np.ndarray  # unit vector towards the light
    ambient: float
    diffuse: float
    color_noise: float


_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_MIN_OBJECT_DEPTH = 0.1  # metres: every object corner stays this far in front of the camera
_MAX_BOX_FRACTION = 0.9  # projected cuboid box below 90 % of the image (SPD's 600 x 440 px rejection)
# Camera draws per frame before giving up. Nearly all frames pass within the first 20 (the distance grows
# 5 % per draw); the rest keep drawing from the same generator, so a scene whose frames all passed within
# 20 draws is drawn exactly as when 20 was the limit, and only settings with no acceptable view get the error.
_CAMERA_ATTEMPTS = 1000


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera-from-world (R, t) for a camera at ``eye`` looking at ``target`` (world y up)."""
    z = target - eye
    z = z / math.sqrt(z @ z)
    x = np.array([-z[2], 0.0, z[0]])  # z x (0, 1, 0)
    x /= math.sqrt(x @ x)
    y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])  # z x x
    R = np.stack([x, y, z])
    R = rot_z(roll) @ R
    return R, -R @ eye


def sample_layout(rng: np.random.Generator, pool: ModelPool, options: SceneOptions, num_frames: int,
                  K: np.ndarray, width: int, height: int) -> SceneLayout:
    """Draw an arrangement (objects, distractors, table, lighting) and ``num_frames`` camera poses.

    Every camera keeps each object's bbox at least ``_MIN_OBJECT_DEPTH`` in front of it (so no
    triangle meets the rasteriser's near plane), each projected bbox under ``_MAX_BOX_FRACTION`` of
    the image, and the centre of at least one NOCS-category object in view. Raises
    :class:`~yopo.io.ConfigError` naming the ``data.synthetic`` camera settings when no camera of
    ``_CAMERA_ATTEMPTS`` draws meets that.
    """
    d0 = float(np.exp(rng.uniform(np.log(options.camera_distance[0]), np.log(options.camera_distance[1]))))
    # Objects are spread over a disc that roughly fills the view at the scene's base distance.
    half_fov = math.atan(0.5 * width / K[0, 0])
    spread = max(0.6 * d0 * math.tan(half_fov), 0.08)
    n_obj = int(rng.integers(options.min_objects, options.max_objects + 1))
    n_dis = int(rng.integers(0, options.max_distractors + 1))
    kinds = [str(rng.choice(NOCS.classes)) for _ in range(n_obj)]
    kinds += [str(rng.choice(list(DISTRACTOR_SYNSETS))) for _ in range(n_dis)]
    azimuth0 = _u(rng, 0.0, 2.0 * np.pi)
    view_dir0 = np.array([math.sin(azimuth0), 0.0, math.cos(azimuth0)])  # from the target towards the camera (horizontal)

    placed: list[tuple[Model, float, np.ndarray]] = []  # (model, footprint radius, xz centre)
    hide_handles = False
    objects: list[PlacedObject] = []
    used: set[tuple[str, int]] = set()
    for kind in kinds:
        # Distinct models within a scene where the pool allows (as each REAL object exists once).
        free = [i for i in range(pool.models_per_class) if (kind, i) not in used]
        index = int(rng.choice(free)) if free else int(rng.integers(0, pool.models_per_class))
        used.add((kind, index))
        model = pool.get(kind, index)
        foot = 0.5 * math.hypot(model.size[0], model.size[2])
        for attempt in range(30):
            # Allow footprints to overlap a little (objects interpenetrate slightly) for tight clutter and occlusion.
            r = spread * math.sqrt(_u(rng, 0.0, 1.0)) * (1.0 + 0.1 * attempt)
            a = _u(rng, 0.0, 2.0 * np.pi)
            xz = np.array([r * math.cos(a), r * math.sin(a)])
            if all(np.linalg.norm(xz - c) >= 0.85 * (foot + f) for _, f, c in placed):
                break
        else:
            continue  # no room left: the scene gets fewer objects
        placed.append((model, foot, xz))
        yaw = _u(rng, 0.0, 2.0 * np.pi)
        if model.class_id == NOCS.class_id("mug") and rng.uniform() < options.handle_hidden_prob:
            hide_handles = True
            # Turn the handle (+x_obj) away from the cameras: R_y(yaw) e_x = (cos yaw, 0, -sin yaw) = -view_dir0,
            # i.e. cos yaw = -view_dir0_x and sin yaw = view_dir0_z.
            yaw = math.atan2(view_dir0[2], -view_dir0[0]) + _u(rng, -0.15, 0.15)
        R_w = rot_y(yaw)
        t_w = np.array([xz[0], 0.5 * model.size[1], xz[1]])
        objects.append(PlacedObject(len(objects) + 1, model, R_w, t_w))
    if not any(o.model.class_id > 0 for o in objects):  # always keep at least one NOCS object
        model = pool.get(kinds[0] if kinds[0] in NOCS.classes else str(NOCS.classes[0]), 0)
        objects.insert(0, PlacedObject(1, model, rot_y(_u(rng, 0.0, 2.0 * np.pi)), np.array([0.0, 0.5 * model.size[1], 0.0])))
        for i, o in enumerate(objects):
            o.inst_id = i + 1

    cameras = []
    sweep = math.radians(options.azimuth_sweep_deg)
    lo_e, hi_e = (math.radians(e) for e in options.camera_elevation_deg)
    if hide_handles:
        # A handle turned away is hidden by the body only in low views from behind it (from high above
        # it shows over the rim), so scenes with such a mug are viewed from the lowest 15 degrees of the
        # elevation range and within 15 degrees of the azimuth the handle was turned away from.
        hi_e = min(hi_e, lo_e + math.radians(15.0))
        sweep = min(sweep, math.radians(15.0))
    corners = [o.t_world + (o.R_world @ (0.5 * o.model.size[:, None] * _BOX_SIGNS.T)).T for o in objects]
    for frame in range(num_frames):
        for attempt in range(_CAMERA_ATTEMPTS):
            d = float(np.clip(d0 * _u(rng, 0.85, 1.15) * (1.0 + 0.05 * attempt), *options.camera_distance))
            az = azimuth0 + _u(rng, -sweep, sweep)
            el = _u(rng, lo_e, hi_e)
            target = np.array([_u(rng, -0.3, 0.3) * spread, _u(rng, 0.0, 0.04), _u(rng, -0.3, 0.3) * spread])
            eye = target + d * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
            R_cw, t_cw = look_at(eye, target, roll=math.radians(_u(rng, -8.0, 8.0)))
            # Keep views whose every object lies wholly in front of the camera (no near-plane clipping)
            # and that show the centre of at least one NOCS-category object.
            cam = [c @ R_cw.T + t_cw for c in corners]
            z_ok = all((p[:, 2] > _MIN_OBJECT_DEPTH).all() for p in cam)
            if z_ok:  # SPD drops a whole image if any box exceeds 600 x 440 px (of 640 x 480)
                boxes = [p[:, :2] / p[:, 2:3] * np.array([K[0, 0], K[1, 1]]) for p in cam]
                z_ok = all(np.ptp(b[:, 0]) < _MAX_BOX_FRACTION * width and np.ptp(b[:, 1]) < _MAX_BOX_FRACTION * height
                           for b in boxes)
            centres = np.array([R_cw @ o.t_world + t_cw for o in objects if o.model.class_id > 0])
            uv = centres[:, :2] / centres[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
            in_view = ((centres[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0)
                       & (uv[:, 1] < height)).any()
            if z_ok and in_view:
                break
        else:  # a rejected camera would clip objects at the near plane or lose the image in SPD's filter
            raise ConfigError(
                f"data.synthetic.camera_distance {list(options.camera_distance)} (with camera_elevation_deg "
                f"{list(options.camera_elevation_deg)}, azimuth_sweep_deg {options.azimuth_sweep_deg}): none of "
                f"{_CAMERA_ATTEMPTS} camera draws for frame {frame} of a scene with {len(objects)} objects "
                f"({', '.join(o.model.class_name for o in objects)}) keeps every object at least "
                f"{_MIN_OBJECT_DEPTH} m in front of the camera with its projected box under "
                f"{round(100 * _MAX_BOX_FRACTION)} % of the {width}x{height} image and a NOCS object's centre "
                "in view; allow larger distances (raise data.synthetic.camera_distance: its maximum bounds how far "
                "a camera may back off from large objects)")
        cameras.append((R_cw, t_cw))

    wall_normal = view_dir0
    wall_offset = -(spread + _u(rng, 0.2, 1.5))  # the wall stands behind the objects, seen from the cameras
    light = np.array([_u(rng, -1.0, 1.0), _u(rng, 0.6, 1.5), _u(rng, -1.0, 1.0)])
    return SceneLayout(
        objects=objects, cameras=cameras,
        table_color=_random_color(rng, (0.0, 0.6), (0.2, 0.9)), table_color2=_random_color(rng, (0.0, 0.6), (0.2, 0.9)),
        table_pattern=int(rng.integers(0, 4)), table_freq=_u(rng, 4.0, 30.0),
        wall_color=_random_color(rng, (0.0, 0.5), (0.3, 1.0)), wall_normal=wall_normal, wall_offset=wall_offset,
        light_dir_world=light / np.linalg.norm(light), ambient=_u(rng, 0.25, 0.5), diffuse=_u(rng, 0.5, 0.9),
        color_noise=_u(rng, 0.0, options.color_noise_max),
    )


# ============================================================================ rasteriser


@dataclass
class Raster:
    """Result of :func:`rasterize`: the front-most triangle per pixel and its inverse depth.

    ``tri`` is -1 where no triangle covers the pixel centre. ``cand_pix``/``cand_tri``
    list every (pixel, front-facing triangle) coverage before the depth test, which
    gives unoccluded silhouettes (used for visibility fractions).
    """

    tri: np.ndarray  # (H*W,) int32
    inv_depth: np.ndarray  # (H*W,) float64, 0 where empty
    cand_pix: np.ndarray  # (M,) int64
    cand_tri: np.ndarray  # (M,) int32


def rasterize(triangles: np.ndarray, K: np.ndarray, width: int, height: int, cull_backfaces: bool = True,
              near: float = 0.02) -> Raster:
    """Z-buffered rasterisation of camera-frame triangles (F, 3, 3) sampled at pixel centres.

    Scanline spans: for every triangle row the covered u-interval comes in closed
    form from the three edge half-planes, so only covered pixels are touched. The
    depth test uses the exact per-pixel inverse depth of the triangle's plane
    (1/z is affine in (u, v) under perspective), so the depth and the 3D point of
    every pixel are exact, not interpolated approximations. Triangles with a
    vertex closer than ``near`` are dropped. With ``cull_backfaces`` only faces
    whose outward normal points towards the camera are drawn (meshes are closed
    and outward-oriented, so the result is identical and twice as fast).
    """
    W, H = int(width), int(height)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tri = np.asarray(triangles, dtype=np.float64)
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(v1 - v0, v2 - v0)
    c = np.einsum("ij,ij->i", n, v0)  # plane n . x = c
    keep = (tri[:, :, 2] > near).all(axis=1) & (np.abs(c) > 1e-15)
    if cull_backfaces:
        keep &= c < 0.0  # camera at the origin sees the outside when (0 - v0) . n > 0
    ids = np.nonzero(keep)[0].astype(np.int32)
    empty = Raster(np.full(W * H, -1, np.int32), np.zeros(W * H), np.zeros(0, np.int64), np.zeros(0, np.int32))
    if len(ids) == 0:
        return empty
    tri, n, c = tri[ids], n[ids], c[ids]
    uv = np.stack([fx * tri[..., 0] / tri[..., 2] + cx, fy * tri[..., 1] / tri[..., 2] + cy], -1)  # (F, 3, 2)
    # Inverse depth plane: 1/z = a u + b v + e.
    a = n[:, 0] / (fx * c)
    b = n[:, 1] / (fy * c)
    e = (n[:, 2] - n[:, 0] * cx / fx - n[:, 1] * cy / fy) / c
    vmin = np.maximum(np.ceil(uv[..., 1].min(axis=1)), 0).astype(np.int64)
    vmax = np.minimum(np.floor(uv[..., 1].max(axis=1)), H - 1).astype(np.int64)
    umin = np.maximum(np.ceil(uv[..., 0].min(axis=1)), 0)
    umax = np.minimum(np.floor(uv[..., 0].max(axis=1)), W - 1)
    ok = (vmax >= vmin) & (umax >= umin)
    if not ok.any():
        return empty
    sel = np.nonzero(ok)[0]
    uv, a, b, e, vmin, vmax, umin, umax, ids = uv[sel], a[sel], b[sel], e[sel], vmin[sel], vmax[sel], umin[sel], umax[sel], ids[sel]
    # Edge half-planes E_k(u, v) = A_k u + B_k v + C_k >= 0 inside (sign fixed by the screen-space area).
    p0, p1, p2 = uv[:, 0], uv[:, 1], uv[:, 2]
    area = (p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0])
    sgn = np.sign(area)
    edges = []
    for pi, pj in ((p0, p1), (p1, p2), (p2, p0)):
        A = -(pj[:, 1] - pi[:, 1]) * sgn
        B = (pj[:, 0] - pi[:, 0]) * sgn
        C = ((pj[:, 1] - pi[:, 1]) * pi[:, 0] - (pj[:, 0] - pi[:, 0]) * pi[:, 1]) * sgn
        edges.append((A, B, C))
    # One entry per (triangle, row).
    nrows = vmax - vmin + 1
    row_tri = np.repeat(np.arange(len(sel)), nrows)
    row_v = (np.arange(len(row_tri)) - np.repeat(np.cumsum(nrows) - nrows, nrows) + vmin[row_tri]).astype(np.float64)
    lo = umin[row_tri].copy()
    hi = umax[row_tri].copy()
    eps = 1e-9
    for A, B, C in edges:
        Ar, rest = A[row_tri], B[row_tri] * row_v + C[row_tri]
        pos, neg, zero = Ar > eps, Ar < -eps, np.abs(Ar) <= eps
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = -rest / Ar
        lo = np.where(pos, np.maximum(lo, np.ceil(bound - 1e-7)), lo)
        hi = np.where(neg, np.minimum(hi, np.floor(bound + 1e-7)), hi)
        hi = np.where(zero & (rest < 0), lo - 1, hi)
    span = (hi - lo + 1).astype(np.int64)
    good = span > 0
    row_tri, row_v, lo, span = row_tri[good], row_v[good], lo[good], span[good]
    if len(span) == 0:
        return empty
    # One entry per covered pixel.
    pix_row = np.repeat(np.arange(len(span)), span)
    pix_u = np.arange(len(pix_row)) - np.repeat(np.cumsum(span) - span, span) + lo[pix_row].astype(np.int64)
    pix_v = row_v[pix_row].astype(np.int64)
    pt = row_tri[pix_row]
    inv = a[pt] * pix_u + b[pt] * pix_v + e[pt]
    pix = pix_v * W + pix_u
    zbuf = np.zeros(W * H, dtype=np.float64)
    np.maximum.at(zbuf, pix, inv)
    win = inv == zbuf[pix]
    tri_map = np.full(W * H, -1, dtype=np.int32)
    tri_map[pix[win]] = ids[pt[win]]
    return Raster(tri_map, zbuf, pix, ids[pt])


# ============================================================================ rendering


@dataclass
class InstanceGT:
    """Ground truth of one placed object in one frame.

    ``R``, ``t``: camera-from-object pose of the bbox centre (OpenCV frame, metres);
    ``size``: metric extents; ``scale`` = ||size||; ``bbox``: [y1, x1, y2, x2] from the
    mask (x2, y2 exclusive) or None if not visible; ``visible_pixels`` / ``silhouette_pixels``:
    mask pixels versus the unoccluded silhouette in the image; ``handle_visible``: for mugs,
    whether at least ``handle_visible_min_fraction`` of the handle's silhouette is visible
    (other classes: 1, as NOCS defaults it).
    """

    inst_id: int
    class_id: int
    model_name: str
    synset: str
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    scale: float
    bbox: np.ndarray | None
    visible_pixels: int
    silhouette_pixels: int
    handle_visible: int
    handle_visible_fraction: float

    @property
    def is_distractor(self) -> bool:
        return self.class_id == 0

    @property
    def sRT(self) -> np.ndarray:
        """4x4 [[sR, t], [0, 0, 0, 1]] (NOCS ``gt_RTs`` convention)."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M


@dataclass
class RenderedFrame:
    """One rendered view, in memory (decoded conventions, not file encodings).

    ``color`` RGB uint8 (H, W, 3); ``mask`` uint8 (H, W) instance ids, 255 background;
    ``coord`` float32 (H, W, 3) NOCS coordinates c = x_obj / s + 0.5 of NOCS-class objects
    (0 elsewhere, i.e. already z-flipped back); ``depth`` float32 metres of everything
    visible (objects, table, wall), with ``depth_noise_mm`` noise when rendered through
    :func:`render_scene` or :func:`generate_dataset` (what REAL depth files store);
    ``depth_foreground`` the exact depth restricted to objects, 0 elsewhere (what CAMERA depth
    files store); ``K`` the 3x3 intrinsics.
    """

    color: np.ndarray
    mask: np.ndarray
    coord: np.ndarray
    depth: np.ndarray
    depth_foreground: np.ndarray
    K: np.ndarray
    instances: list[InstanceGT]

    def nocs_instances(self) -> list[InstanceGT]:
        """Visible NOCS-class instances in ascending id order (the order of NOCS/SPD GT lists)."""
        return [i for i in self.instances if i.class_id > 0 and i.visible_pixels > 0]


_NOISE_TILE: np.ndarray | None = None
_NOISE_TILE_MIN = 2_000_000


def _noise(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` standard-normal float32 values: a random window of a fixed tile (fast and seed-determined).

    The window starts in [0, span - n) with span = max(2n, 2M), a range that depends on ``n`` only:
    drawing it from the current tile's length made an image depend on the largest image the process
    had rendered before. The tile grows to the largest span needed; its values do not depend on its
    length (``standard_normal`` of one seed yields the same prefix at any length), so every image
    keeps the bytes it had when rendered first in a fresh process.
    """
    global _NOISE_TILE
    span = max(2 * n, _NOISE_TILE_MIN)
    if _NOISE_TILE is None or len(_NOISE_TILE) < span:
        _NOISE_TILE = np.random.default_rng(12345).standard_normal(span, dtype=np.float32)
    start = int(rng.integers(0, span - n))
    return _NOISE_TILE[start:start + n]


_RAY_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _pixel_rays(K: np.ndarray, W: int, H: int) -> tuple[np.ndarray, ...]:
    """Flattened ray slopes dx = (u - cx) / fx, dy = (v - cy) / fy (float64 and float32, full and half
    resolution) and a row-dependent wall brightness gradient at half resolution; cached per (K, W, H)."""
    key = (W, H, *np.asarray(K, np.float64).ravel().tolist())
    if key not in _RAY_CACHE:
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        u = (np.arange(W, dtype=np.float64) - K[0, 2]) / K[0, 0]
        v = (np.arange(H, dtype=np.float64) - K[1, 2]) / K[1, 1]
        dx = np.broadcast_to(u[None, :], (H, W)).ravel().copy()
        dy = np.broadcast_to(v[:, None], (H, W)).ravel().copy()
        dx2 = dx.reshape(H, W)[::2, ::2].ravel().astype(np.float32)
        dy2 = dy.reshape(H, W)[::2, ::2].ravel().astype(np.float32)
        rows = np.arange(0, H, 2, dtype=np.float32)
        row2 = np.broadcast_to((0.9 + 0.2 * rows / H)[:, None], (len(rows), (W + 1) // 2)).ravel().copy()
        _RAY_CACHE[key] = (dx, dy, dx.astype(np.float32), dy.astype(np.float32), dx2, dy2, row2)
    return _RAY_CACHE[key]


def _background_hits(R_wc: np.ndarray, eye: np.ndarray, wall_normal: np.ndarray, wall_offset: float,
                     dx: np.ndarray, dy: np.ndarray, with_points: bool = True
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Depth (0 where nothing is hit), on-table flag and world (x, z) of the table/wall hit per ray.

    ``dx``, ``dy`` are float32 ray slopes; the world ray direction R_wc [dx, dy, 1] is affine in them.
    """
    def affine(row: np.ndarray) -> np.ndarray:
        out = np.float32(row[0]) * dx
        out += np.float32(row[1]) * dy
        out += np.float32(row[2])
        return out

    dwy = affine(R_wc[1])
    denom = affine(wall_normal @ R_wc)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s_table = np.float32(-eye[1]) / dwy
        s_table[dwy >= -1e-6] = np.inf
        s_wall = np.float32(wall_offset - eye @ wall_normal) / denom
    s_wall[~(s_wall > 0)] = np.inf
    on_table = s_table <= s_wall
    depth = np.minimum(s_table, s_wall)
    depth[np.isinf(depth)] = 0.0
    if not with_points:
        return depth, on_table, None, None
    hx = np.float32(eye[0]) + depth * affine(R_wc[0])
    hz = np.float32(eye[2]) + depth * affine(R_wc[2])
    return depth, on_table, hx, hz


def _table_texture(layout: SceneLayout, xw: np.ndarray, zw: np.ndarray) -> np.ndarray:
    f = np.float32(layout.table_freq)
    c1 = layout.table_color.astype(np.float32)
    c2 = layout.table_color2.astype(np.float32)
    if layout.table_pattern == 0:  # plain
        return np.broadcast_to(c1[None], (len(xw), 3))
    if layout.table_pattern == 1:  # wood-like stripes
        w = 0.5 + 0.5 * np.sin(f * xw + 2.0 * np.sin(np.float32(0.3) * f * zw))
    elif layout.table_pattern == 2:  # checker
        w = ((np.floor(np.float32(0.3) * f * xw) + np.floor(np.float32(0.3) * f * zw)) % 2).astype(np.float32)
    else:  # smooth blobs
        w = 0.5 + 0.25 * (np.sin(f * xw) + np.sin(np.float32(0.7) * f * zw + np.float32(1.3)))
    w = w.astype(np.float32)[:, None]
    return c1[None] + (c2 - c1)[None] * w


def render_frame(layout: SceneLayout, frame: int, K: np.ndarray, width: int, height: int,
                 options: SceneOptions | None = None, rng: np.random.Generator | None = None,
                 cull_backfaces: bool = True) -> RenderedFrame:
    """Render view ``frame`` of ``layout``: colour, mask, NOCS map, depth and per-instance GT.

    All maps come from one z-buffer, so they agree pixel for pixel. ``rng`` draws
    the image noise (no noise when None).
    """
    options = options or SceneOptions()
    W, H = int(width), int(height)
    K = np.asarray(K, dtype=np.float64)
    R_cw, t_cw = layout.cameras[frame]
    objs = layout.objects
    poses = [(R_cw @ o.R_world, R_cw @ o.t_world + t_cw) for o in objs]
    tris, obj_of_tri, part_of_tri = [], [], []
    for k, (o, (R, t)) in enumerate(zip(objs, poses)):
        m = o.model.mesh
        v = m.vertices @ R.T + t
        tris.append(v[m.faces])
        obj_of_tri.append(np.full(len(m.faces), k, np.int32))
        part_of_tri.append(m.parts)
    tris_a = np.concatenate(tris)
    obj_of_tri_a = np.concatenate(obj_of_tri)
    part_of_tri_a = np.concatenate(part_of_tri)
    ras = rasterize(tris_a, K, W, H, cull_backfaces=cull_backfaces)

    # Per-pixel rays d = K^-1 [u, v, 1] (z component 1, so a point at depth z is z d).
    dx, dy, dx32, dy32, dx2, dy2, row2 = _pixel_rays(K, W, H)

    fg = np.nonzero(ras.tri >= 0)[0]
    tri_fg = ras.tri[fg]
    obj_fg = obj_of_tri_a[tri_fg]
    z_fg = 1.0 / ras.inv_depth[fg]
    X_fg = np.stack([dx[fg] * z_fg, dy[fg] * z_fg, z_fg], -1)

    mask = np.full(W * H, 255, np.uint8)
    mask[fg] = np.array([o.inst_id for o in objs], np.uint8)[obj_fg]
    coord = np.zeros((W * H, 3), np.float32)
    depth_fg = np.zeros(W * H, np.float32)
    depth_fg[fg] = z_fg

    # Background: the table plane (world y = 0) and the wall behind it, intersected analytically.
    # The ray direction in the world is affine in (dx, dy): d_w = R_wc [dx, dy, 1].
    R_wc = R_cw.T
    eye = -R_wc @ t_cw
    nw = layout.wall_normal
    depth_bg, _, _, _ = _background_hits(R_wc, eye, nw, layout.wall_offset, dx32, dy32, with_points=False)
    depth = np.where(ras.tri >= 0, depth_fg, depth_bg)

    # Background colour: smooth, so it is shaded at half resolution and upsampled (the depth above is exact).
    h2, w2 = (H + 1) // 2, (W + 1) // 2
    d2, on_table, hx, hz = _background_hits(R_wc, eye, nw, layout.wall_offset, dx2, dy2)
    table_shade = layout.ambient + layout.diffuse * max(layout.light_dir_world[1], 0.0)
    wall_shade = layout.ambient + layout.diffuse * max(float(layout.light_dir_world @ layout.wall_normal), 0.0)
    shade = np.full(len(d2), np.float32(table_shade))
    for o in objs:  # soft contact shadows around the objects' footprints
        foot = 0.5 * math.hypot(o.model.size[0], o.model.size[2])
        r2 = ((hx - np.float32(o.t_world[0])) ** 2 + (hz - np.float32(o.t_world[2])) ** 2) * np.float32(1.0 / (1.2 * foot) ** 2)
        shade *= 1.0 - 0.45 * np.exp(-2.0 * np.minimum(r2, 20.0))
    table_rgb = _table_texture(layout, hx, hz) * shade[:, None]
    wall_rgb = (layout.wall_color * wall_shade).astype(np.float32)[None] * row2[:, None]
    bg = np.where(on_table[:, None], table_rgb, wall_rgb).reshape(h2, w2, 3)
    color = cv2.resize(bg, (W, H), interpolation=cv2.INTER_LINEAR).reshape(W * H, 3)

    if len(fg):
        n_tri = np.cross(tris_a[:, 1] - tris_a[:, 0], tris_a[:, 2] - tris_a[:, 0])
        n_tri /= np.maximum(np.linalg.norm(n_tri, axis=1, keepdims=True), 1e-30)
        # Flat shading: one colour per triangle (view vector at its centroid), gathered per pixel;
        # Lambert + Blinn-Phong with one directional light and ambient.
        light_c = R_cw @ layout.light_dir_world
        nrm = n_tri
        albedo = np.stack([o.model.part_colors for o in objs])[obj_of_tri_a, part_of_tri_a]
        lam = np.clip(nrm @ light_c, 0.0, None)
        view = -tris_a.mean(axis=1)
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        half = light_c[None] + view
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
        shin = np.array([o.model.shininess for o in objs])[obj_of_tri_a]
        spec = np.where(shin > 0, np.clip(np.einsum("ij,ij->i", nrm, half), 0.0, 1.0) ** np.maximum(shin, 1.0), 0.0)
        tri_rgb = (albedo * (layout.ambient + layout.diffuse * lam)[:, None] + 0.35 * spec[:, None]).astype(np.float32)
        color[fg] = tri_rgb[tri_fg]
        # NOCS coordinates: c = R^T (x - t) / s + 0.5 for NOCS-class objects only (float64: exact).
        for k, (o, (R, t)) in enumerate(zip(objs, poses)):
            if o.model.class_id == 0:
                continue
            sel = np.nonzero(obj_fg == k)[0]
            if len(sel):
                coord[fg[sel]] = np.clip((X_fg[sel] - t) @ (R / o.model.scale) + 0.5, 0.0, 1.0)

    if rng is not None and layout.color_noise > 0:
        color += _noise(rng, color.size).reshape(color.shape) * np.float32(layout.color_noise / 255.0)
    np.maximum(color, 0.0, out=color)
    color_u8 = cv2.convertScaleAbs(color.reshape(H, W, 3), alpha=255.0)  # rounds and saturates to 0..255

    # Per-instance visibility from the same raster.
    vis_counts = np.bincount(obj_fg, minlength=len(objs))
    cand_obj = obj_of_tri_a[ras.cand_tri]
    cand_handle = part_of_tri_a[ras.cand_tri] == PART_HANDLE
    flags = np.zeros(W * H, bool)
    mask2d = mask.reshape(H, W)
    mug_id = NOCS.class_id("mug")
    instances = []
    for k, (o, (R, t)) in enumerate(zip(objs, poses)):
        sel = cand_obj == k
        flags[:] = False
        flags[ras.cand_pix[sel]] = True
        silhouette = int(flags.sum())
        handle_visible, handle_frac = 1, 1.0
        if o.model.class_id == mug_id:
            flags[:] = False
            flags[ras.cand_pix[sel & cand_handle]] = True
            handle_sil = int(flags.sum())
            vis_handle = int(((part_of_tri_a[tri_fg] == PART_HANDLE) & (obj_fg == k)).sum())
            handle_frac = vis_handle / handle_sil if handle_sil else 0.0
            handle_visible = int(handle_frac >= options.handle_visible_min_fraction)
        bbox = None
        if vis_counts[k] > 0:
            ys, xs = np.nonzero(mask2d == o.inst_id)
            bbox = np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], dtype=np.int32)
        instances.append(InstanceGT(o.inst_id, o.model.class_id, o.model.name, o.model.synset, R, t,
                                    o.model.size.copy(), o.model.scale, bbox, int(vis_counts[k]), silhouette,
                                    handle_visible, float(handle_frac)))
    return RenderedFrame(color_u8, mask2d, coord.reshape(H, W, 3),
                         depth.reshape(H, W).astype(np.float32), depth_fg.reshape(H, W).astype(np.float32), K, instances)


def flavour_intrinsics(flavour: str, width: int = 640, height: int = 480) -> np.ndarray:
    """K of a flavour (REAL or CAMERA intrinsics), scaled if the image is not 640x480.

    The files record no K, so this is the reader's rule (:func:`yopo.categories.dataset_intrinsics`,
    which derives K from the image size): what is rendered at any size reads back with the same K.
    """
    _check_flavour(flavour)
    return dataset_intrinsics(flavour, width, height)


def _check_flavour(flavour: str) -> None:
    if flavour not in FLAVOURS:
        raise ConfigError(f"flavour: {flavour!r} is not allowed; allowed values: {', '.join(FLAVOURS)}")


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ConfigError(f"split: {split!r} is not allowed; allowed values: {', '.join(SPLITS)}")


def scene_rng(seed: int, flavour: str, split: str, scene: int) -> np.random.Generator:
    """The generator of scene ``scene``: independent of how many scenes are generated."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _FLAVOUR_ID[flavour], _SPLIT_ID[split], int(scene)]))


def render_scene(seed: int = 0, flavour: str = "real", split: str = "train", scene: int = 0, frame: int = 0,
                 width: int = 640, height: int = 480, **scene_options: Any) -> RenderedFrame:
    """Render one frame of one scene in memory, exactly as :func:`generate_dataset` would write it.

    Scene ``scene`` of (seed, flavour, split) holds ``frames_per_scene`` (REAL) or 10
    (CAMERA) frames; ``frame`` picks one. Returns a :class:`RenderedFrame`.
    """
    _check_flavour(flavour)
    _check_split(split)
    options = SceneOptions.from_mapping(scene_options)
    pool = ModelPool(seed, flavour, split, options.models_per_class)
    frames = _frames_per_scene(flavour, options)
    if not 0 <= frame < frames:
        raise ConfigError(f"frame: {frame} out of range 0..{frames - 1}")
    K = flavour_intrinsics(flavour, width, height)
    rng = scene_rng(seed, flavour, split, scene)
    layout = sample_layout(rng, pool, options, frames, K, width, height)
    return next(render_frames(layout, rng, K, width, height, options, seed, scene, frame + 1, start=frame))


def render_scene_frames(seed: int = 0, flavour: str = "real", split: str = "train", scene: int = 0,
                        width: int = 640, height: int = 480, **scene_options: Any) -> list[RenderedFrame]:
    """All frames of one scene in memory (what :func:`generate_dataset` writes for it), in order."""
    _check_flavour(flavour)
    _check_split(split)
    options = SceneOptions.from_mapping(scene_options)
    pool = ModelPool(seed, flavour, split, options.models_per_class)
    frames = _frames_per_scene(flavour, options)
    K = flavour_intrinsics(flavour, width, height)
    rng = scene_rng(seed, flavour, split, scene)
    layout = sample_layout(rng, pool, options, frames, K, width, height)
    return list(render_frames(layout, rng, K, width, height, options, seed, scene, frames))


def render_frames(layout: SceneLayout, rng: np.random.Generator, K: np.ndarray, width: int, height: int,
                  options: SceneOptions, seed: int, scene: int, stop: int, start: int = 0) -> Iterator[RenderedFrame]:
    """Frames ``start .. stop - 1`` of a scene, rendered lazily, exactly as :func:`generate_dataset` writes them.

    ``layout`` was drawn by :func:`sample_layout` from ``rng`` (the scene's :func:`scene_rng`),
    which then gives each frame's noise generator in frame order (so frames before ``start``
    still take their draw, unrendered); ``depth_noise_mm`` noise comes from its own
    (``seed``, ``scene``, frame) generator. The one per-frame render path of the generator,
    :func:`render_scene`, :func:`render_scene_frames` and ``benchmarks/bench_synth.py``.
    """
    for f in range(int(stop)):
        noise_rng = np.random.default_rng(rng.integers(0, 2**63))
        if f < start:
            continue
        frame = render_frame(layout, f, K, width, height, options, noise_rng)
        if options.depth_noise_mm > 0:
            dn = np.random.default_rng(np.random.SeedSequence([int(seed), 99, int(scene), f]))
            frame.depth = _noisy_depth(frame.depth, dn, options.depth_noise_mm)
        yield frame


def _frames_per_scene(flavour: str, options: SceneOptions) -> int:
    return options.frames_per_scene if flavour == "real" else CAMERA_FRAMES_PER_FOLDER


def _noisy_depth(depth: np.ndarray, rng: np.random.Generator, std_mm: float) -> np.ndarray:
    noisy = depth + rng.normal(0.0, std_mm / 1000.0, size=depth.shape).astype(np.float32)
    return np.where(depth > 0, np.maximum(noisy, 0.0), 0.0).astype(np.float32)


# ============================================================================ encodings


def encode_color(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 -> the BGR array ``cv2.imwrite`` stores as ``_color.png``."""
    return np.ascontiguousarray(rgb[..., ::-1])


def encode_mask(mask: np.ndarray) -> np.ndarray:
    """Instance ids (255 background) -> 3 equal uint8 channels (loaders read channel 2)."""
    return np.repeat(np.asarray(mask, np.uint8)[..., None], 3, axis=2)


def decode_mask(image: np.ndarray) -> np.ndarray:
    """``cv2.imread(_mask.png)`` -> instance ids (channel 2, 255 background)."""
    return image[..., 2] if image.ndim == 3 else image


def encode_coord(coord: np.ndarray) -> np.ndarray:
    """NOCS map c (H, W, 3) in [0, 1] -> OpenCV BGR uint8 with the z flip: (1 - c_z, c_y, c_x) x 255.

    Pixels where c == 0 in all channels (background) stay 0.
    """
    c = np.ascontiguousarray(coord, dtype=np.float32)
    scaled = cv2.convertScaleAbs(c, alpha=255.0)  # round(255 c), saturated; c >= 0
    out = np.ascontiguousarray(scaled[..., ::-1])
    bits = c.view(np.uint32)  # +0.0 has all bits clear: background test without a strided reduction
    fg = (bits[..., 0] | bits[..., 1] | bits[..., 2]) != 0
    out[..., 0] = np.where(fg, 255 - out[..., 0], 0)  # round(255 (1 - z)) = 255 - round(255 z)
    return out


def decode_coord(image: np.ndarray) -> np.ndarray:
    """``cv2.imread(_coord.png)`` -> NOCS coordinates in [0, 1] (RGB order, /255, z = 1 - z), float32."""
    c = image[..., (2, 1, 0)].astype(np.float32) / 255.0
    c[..., 2] = 1.0 - c[..., 2]
    return c


def encode_depth_real(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres -> REAL ``_depth.png``: uint16 millimetres (0 invalid)."""
    return np.clip(np.rint(np.asarray(depth_m, np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def encode_depth_camera(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres -> CAMERA ``_depth.png``: 3 x uint8, depth_mm = 256 * ch1 + ch2, ch0 = 0."""
    mm = encode_depth_real(depth_m)
    out = np.zeros(mm.shape + (3,), np.uint8)
    out[..., 1] = (mm >> 8).astype(np.uint8)
    out[..., 2] = (mm & 0xFF).astype(np.uint8)
    return out


def decode_depth(image: np.ndarray) -> np.ndarray:
    """``cv2.imread(_depth.png, -1)`` (either flavour) -> uint16 millimetres.

    numpy-2 safe: the CAMERA channels are cast to uint16 *before* the multiplication
    by 256 (multiplying the uint8 array by the Python int 256 raises under NEP 50).
    """
    if image.ndim == 3:
        return image[..., 1].astype(np.uint16) * np.uint16(256) + image[..., 2].astype(np.uint16)
    if image.dtype != np.uint16:
        raise ValueError(f"depth image must be uint16 (REAL) or 3-channel uint8 (CAMERA), got {image.dtype}")
    return image


# ============================================================================ writers


# zlib strategy and PNG row filter per map (measured with cv2 at level 1): noisy colour compresses
# about as well with Huffman-only coding and a SUB filter at twice the speed; the piecewise-constant
# mask suits run-length coding; the smooth NOCS and depth maps suit the SUB/UP filters.
_PNG_PARAMS = {
    "color": (cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY, cv2.IMWRITE_PNG_FILTER_SUB),
    "mask": (cv2.IMWRITE_PNG_STRATEGY_RLE, cv2.IMWRITE_PNG_FILTER_NONE),
    "coord": (cv2.IMWRITE_PNG_STRATEGY_FILTERED, cv2.IMWRITE_PNG_FILTER_SUB),
    "depth": (cv2.IMWRITE_PNG_STRATEGY_FILTERED, cv2.IMWRITE_PNG_FILTER_SUB),
    "depth_rg": (cv2.IMWRITE_PNG_STRATEGY_FILTERED, cv2.IMWRITE_PNG_FILTER_UP),
}


def _png_bytes(image: np.ndarray, level: int, kind: str = "depth") -> bytes:
    strategy, row_filter = _PNG_PARAMS[kind]
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level), cv2.IMWRITE_PNG_STRATEGY, strategy,
              cv2.IMWRITE_PNG_FILTER, row_filter]
    ok, buf = cv2.imencode(".png", image, params)
    if not ok:  # pragma: no cover - cv2 failure
        raise RuntimeError("cv2.imencode failed")
    return buf.tobytes()


def _obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    lines = ["# yopo synthetic model (procedural); vertices in the NOCS frame"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a} {b} {c}" for a, b, c in (faces + 1)]
    return "\n".join(lines) + "\n"


def _write_text_if_changed(path: Path, text: str) -> None:
    try:
        if path.read_text(encoding="utf-8") == text:
            return
    except (FileNotFoundError, UnicodeDecodeError, OSError):
        pass
    write_text_atomic(path, text)


def write_model(out_dir: Path, flavour: str, split: str, model: Model) -> list[Path]:
    """Write one model's files in the official layout (see the module docstring); returns the paths.

    Files whose content is already identical are left untouched.
    """
    root = Path(out_dir) / _MODEL_ROOT[(flavour, split)]
    mesh = model.mesh
    if flavour == "real":
        obj = root / f"{model.name}.obj"
        txt = root / f"{model.name}.txt"
        _write_text_if_changed(obj, _obj_text(mesh.vertices, mesh.faces))
        _write_text_if_changed(txt, "{:.6f} {:.6f} {:.6f}\n".format(*model.size))
        return [obj, txt]
    v = mesh.vertices / model.scale * np.array([1.0, 1.0, -1.0])  # unit diagonal, ShapeNet z sign
    folder = root / model.synset / model.name
    _write_text_if_changed(folder / "model.obj", _obj_text(v, mesh.faces[:, ::-1]))  # mirrored: keep faces outward
    bbox = np.stack([v.max(axis=0), v.min(axis=0)])
    _write_text_if_changed(folder / "bbox.txt", "\n".join(" ".join(f"{x:.6f}" for x in row) for row in bbox) + "\n")
    return [folder / "model.obj", folder / "bbox.txt"]


def meta_lines(frame: RenderedFrame, flavour: str) -> str:
    """``_meta.txt`` content: one line per placed object, line k = instance k."""
    lines = []
    for inst in frame.instances:
        if flavour == "real":
            lines.append(f"{inst.inst_id} {inst.class_id} {inst.model_name}")
        else:
            lines.append(f"{inst.inst_id} {inst.class_id} {inst.synset} {inst.model_name}")
    return "\n".join(lines) + "\n"


def gt_record(frame: RenderedFrame) -> dict[str, np.ndarray]:
    """The NOCS ``gt_*`` arrays of a frame (visible NOCS-class instances, ascending id)."""
    inst = frame.nocs_instances()
    n = len(inst)
    return {
        "gt_class_ids": np.array([i.class_id for i in inst], dtype=np.int64),
        "gt_bboxes": np.array([i.bbox for i in inst], dtype=np.int32).reshape(n, 4),
        "gt_RTs": np.array([i.sRT for i in inst], dtype=np.float64).reshape(n, 4, 4),
        "gt_scales": np.array([i.size / i.scale for i in inst], dtype=np.float32).reshape(n, 3),
        "gt_handle_visibility": np.array([i.handle_visible for i in inst], dtype=np.int64),
    }


def _replace_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path`` and rename it into place.

    Atomic (an interrupted run never leaves a partial file under the final name) but
    not fsynced: the generator's outputs are reproducible from the seed, so a power
    cut costs a re-run, while per-file fsyncs would cost more time than rendering.
    """
    with atomic_write(path, "wb", fsync=False) as fh:
        fh.write(data)


def _dump_pickle(path: Path, obj: Any) -> None:
    _replace_bytes(path, pickle.dumps(obj, protocol=4))


@dataclass
class _Plan:
    """Where scene ``index`` of a (flavour, split) goes and which frames it has."""

    index: int
    folder: str  # relative to the image root: scene_{k} or {XXXXX}
    frames: int
    first_image: int


def plan_scenes(flavour: str, num_images: int, options: SceneOptions) -> list[_Plan]:
    """Split ``num_images`` into scene folders (REAL ``scene_1..``, CAMERA ``00000..``)."""
    per = _frames_per_scene(flavour, options)
    plans, done, k = [], 0, 0
    while done < num_images:
        n = min(per, num_images - done)
        folder = f"scene_{k + 1}" if flavour == "real" else f"{k:05d}"
        plans.append(_Plan(k, folder, n, done))
        done += n
        k += 1
    return plans


def _stamp(flavour: str, split: str, seed: int, width: int, height: int, options: SceneOptions, plan: _Plan) -> dict:
    opts = {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.__dict__.items()}
    if flavour == "camera":  # no effect on CAMERA files: changing it must not re-render identical scenes
        del opts["frames_per_scene"]
    # /2: a camera that fails the acceptance test is redrawn (/1 kept the last of 20), which changes
    # a few scenes of the same seed, so a tree written by /1 is rendered again rather than mixed
    return {"generator": "yopo.data.synthetic/2", "flavour": flavour, "split": split, "seed": int(seed),
            "width": int(width), "height": int(height), "scene": plan.index, "frames": plan.frames, "options": opts}


STAMP_NAME = ".synth_done.json"


def _gt_paths(out: Path, flavour: str, split: str, folder: str, frame: int) -> list[Path]:
    if split != "test":
        return []
    if flavour == "real":
        return [out / _GTS_ROOT[(flavour, split)] / f"results_real_test_{folder}_{frame:04d}.pkl",
                out / _NOCS_RESULTS_ROOT[(flavour, split)] / f"results_test_{folder}_{frame:04d}.pkl"]
    return [out / _GTS_ROOT[(flavour, split)] / f"results_val_{folder}_{frame:04d}.pkl",
            out / _NOCS_RESULTS_ROOT[(flavour, split)] / f"results_val_{folder}_{frame:04d}.pkl"]


def _write_gt(out: Path, flavour: str, split: str, plan: _Plan, frame_idx: int, frame: RenderedFrame) -> None:
    gts_path, nocs_path = _gt_paths(out, flavour, split, plan.folder, frame_idx)
    image_path = f"{_IMAGE_ROOT[(flavour, split)]}/{plan.folder}/{frame_idx:04d}"
    rec = gt_record(frame)
    image_id = plan.first_image + frame_idx
    if flavour == "real":  # the official gts/real_test pickles hold only these two keys
        _dump_pickle(gts_path, {"gt_RTs": rec["gt_RTs"], "image_path": image_path})
    else:
        obj_list = [f"{_MODEL_ROOT[(flavour, split)]}/{i.synset}/{i.model_name}/model.obj" for i in frame.nocs_instances()]
        _dump_pickle(gts_path, {"gt_class_ids": rec["gt_class_ids"], "gt_bboxes": rec["gt_bboxes"],
                                "gt_scales": rec["gt_scales"], "gt_RTs": rec["gt_RTs"], "obj_list": obj_list,
                                "image_id": image_id, "image_path": image_path,
                                "handle_visibility": rec["gt_handle_visibility"]})
    # NOCS result pickles (SPD reads their gt_* fields); no predictions: empty pred_* arrays.
    _dump_pickle(nocs_path, {"image_id": image_id, "image_path": image_path, **rec,
                             "pred_class_ids": np.zeros(0, np.int64), "pred_bboxes": np.zeros((0, 4), np.int32),
                             "pred_scores": np.zeros(0, np.float32), "pred_RTs": np.zeros((0, 4, 4)),
                             "pred_scales": np.zeros((0, 3), np.float32)})


def _write_frame_files(folder: Path, frame_idx: int, frame: RenderedFrame, flavour: str, level: int) -> None:
    """Write the five per-frame files into ``folder``, a private temporary scene folder.

    Plain writes suffice here: nothing in the temporary folder is visible under its
    final name until the whole folder is renamed into place.
    """
    p = folder / f"{frame_idx:04d}"
    if flavour == "real":
        depth, depth_kind = encode_depth_real(frame.depth), "depth"
    else:
        depth, depth_kind = encode_depth_camera(frame.depth_foreground), "depth_rg"
    for suffix, kind, image in (("color", "color", encode_color(frame.color)), ("mask", "mask", encode_mask(frame.mask)),
                                ("coord", "coord", encode_coord(frame.coord)), ("depth", depth_kind, depth)):
        Path(f"{p}_{suffix}.png").write_bytes(_png_bytes(image, level, kind))
    Path(f"{p}_meta.txt").write_text(meta_lines(frame, flavour), encoding="utf-8")


def _scene_complete(out: Path, final: Path, stamp: dict, flavour: str, split: str, plan: _Plan) -> bool:
    try:
        with open(final / STAMP_NAME, encoding="utf-8") as fh:
            if json.load(fh) != stamp:
                return False
    except (FileNotFoundError, json.JSONDecodeError, OSError):
        return False
    needed = [final / f"{f:04d}_{kind}" for f in range(plan.frames)
              for kind in ("color.png", "mask.png", "coord.png", "depth.png", "meta.txt")]
    needed += [p for f in range(plan.frames) for p in _gt_paths(out, flavour, split, plan.folder, f)]
    if not all(p.is_file() for p in needed):
        return False
    models = out / _MODEL_ROOT[(flavour, split)]
    for f in range(plan.frames):  # every model the scene's meta files name must exist too
        for line in (final / f"{f:04d}_meta.txt").read_text(encoding="utf-8").splitlines():
            words = line.split()
            files = ([models / f"{words[2]}.obj", models / f"{words[2]}.txt"] if flavour == "real"
                     else [models / words[2] / words[3] / "model.obj", models / words[2] / words[3] / "bbox.txt"])
            if not all(p.is_file() for p in files):
                return False
    return True


def generate_scene(out_dir: str | os.PathLike, flavour: str, split: str, plan: _Plan, seed: int, width: int,
                   height: int, options: SceneOptions, pool: ModelPool) -> tuple[bool, list[RenderedFrame] | None]:
    """Render and write one scene folder atomically (temp folder, then rename).

    Returns (written, frames): ``written`` is False when an identical complete scene
    (same stamp, all files present) was already there and was skipped.
    """
    out = Path(out_dir)
    root = out / _IMAGE_ROOT[(flavour, split)]
    final = root / plan.folder
    stamp = _stamp(flavour, split, seed, width, height, options, plan)
    if _scene_complete(out, final, stamp, flavour, split, plan):
        return False, None
    K = flavour_intrinsics(flavour, width, height)
    rng = scene_rng(seed, flavour, split, plan.index)
    layout = sample_layout(rng, pool, options, _frames_per_scene(flavour, options), K, width, height)
    root.mkdir(parents=True, exist_ok=True)
    # A killed earlier run leaves its staging folder behind: remove those of dead writers first.
    clean_stale_temps(root, recursive=False)
    tmp = make_temp_dir(root, f"scene.{plan.folder}")
    frames = []
    try:
        for f, frame in enumerate(render_frames(layout, rng, K, width, height, options, seed, plan.index,
                                                plan.frames)):
            _write_frame_files(tmp, f, frame, flavour, options.png_compression)
            frames.append(frame)
        # Models before the scene becomes visible, so a complete scene never references a missing model.
        for o in layout.objects:
            if o.model.name not in pool.written:
                write_model(out, flavour, split, o.model)
                pool.written.add(o.model.name)
        for f, frame in enumerate(frames):
            if split == "test":
                _write_gt(out, flavour, split, plan, f, frame)
        (tmp / STAMP_NAME).write_text(json.dumps(stamp, indent=1) + "\n", encoding="utf-8")
        if final.exists():  # an incomplete or different scene: replace it
            trash = make_temp_dir(root, f"old.{plan.folder}")
            os.replace(final, trash / "old")
            shutil.rmtree(trash, ignore_errors=True)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return True, frames


def _scene_stats(frames: Sequence[RenderedFrame]) -> np.ndarray:
    """Per-scene counts: visible instances per class id 0..6, mugs, mugs with a hidden handle."""
    stats = np.zeros(NOCS.num_classes + 3, np.int64)
    mug = NOCS.class_id("mug")
    for fr in frames:
        for inst in fr.instances:
            if inst.visible_pixels:
                stats[inst.class_id] += 1
                if inst.class_id == mug:
                    stats[-2] += 1
                    stats[-1] += inst.handle_visible == 0
    return stats


_WORKER_POOL: dict[tuple, ModelPool] = {}


def _scene_job(job: tuple) -> tuple[int, bool, np.ndarray]:
    """Worker entry of :func:`generate_dataset` with ``jobs > 1`` (one model pool per process)."""
    out, flavour, split, plan, seed, width, height, options = job
    key = (seed, flavour, split, options.models_per_class)
    pool = _WORKER_POOL.setdefault(key, ModelPool(seed, flavour, split, options.models_per_class))
    written, frames = generate_scene(out, flavour, split, plan, seed, width, height, options, pool)
    return plan.frames, written, _scene_stats(frames or [])


def generate_dataset(out_dir: str | os.PathLike, flavour: str, split: str, num_images: int, seed: int = 0,
                     width: int = 640, height: int = 480, progress: bool | Callable[[int, int], None] = False,
                     jobs: int = 1, **scene_options: Any) -> dict[str, Any]:
    """Write ``num_images`` frames of a flavour/split in the official NOCS layout under ``out_dir``.

    ``flavour`` is "real" (``Real/{train,test}/scene_k``, uint16 depth, REAL intrinsics)
    or "camera" (``CAMERA/{train,val}/XXXXX``, RG-encoded foreground depth, CAMERA
    intrinsics); ``split`` is "train" or "test" (CAMERA test = ``val``). Test splits also
    get ``gts/`` and ``results/nocs_results/`` pickles. Scenes already complete with the
    same arguments are skipped; others are (re)written atomically. ``scene_options`` are
    :class:`SceneOptions` fields. ``progress``: True prints periodic lines with rate and
    ETA to stderr; a callable gets (images done, total). ``jobs`` > 1 renders scenes in
    that many processes (the output is identical: every scene has its own seed). Returns
    a summary dict (also written to ``out_dir/synthetic_{flavour}_{split}.json``).
    """
    _check_flavour(flavour)
    _check_split(split)
    if int(num_images) < 0:
        raise ConfigError(f"num_images: {num_images} must be >= 0")
    if int(width) < 64 or int(height) < 64:
        raise ConfigError(f"width/height: {width}x{height} is too small (minimum 64x64)")
    if int(jobs) < 1:
        raise ConfigError(f"jobs: {jobs} must be >= 1")
    options = SceneOptions.from_mapping(scene_options)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(out)  # what killed earlier runs left behind (their writers are gone)
    plans = plan_scenes(flavour, int(num_images), options)
    t0 = time.perf_counter()
    done = written = skipped = 0
    stats = np.zeros(NOCS.num_classes + 3, np.int64)
    last_report = t0

    def account(n: int, was_written: bool, scene_stats: np.ndarray) -> None:
        nonlocal done, written, skipped, last_report
        done += n
        if was_written:
            written += n
            stats[:] += scene_stats
        else:
            skipped += n
        now = time.perf_counter()
        if callable(progress):
            progress(done, int(num_images))
        elif progress and (now - last_report > 2.0 or done == num_images):
            rate = written / max(now - t0, 1e-9)
            eta = (num_images - done) / rate if rate > 0 else 0.0
            print(f"synth {flavour}/{split}: {done}/{num_images} images ({skipped} skipped), "
                  f"{rate:.1f} img/s, ETA {eta:.0f} s", file=sys.stderr, flush=True)
            last_report = now

    if int(jobs) == 1 or len(plans) <= 1:
        pool = ModelPool(seed, flavour, split, options.models_per_class)
        for plan in plans:
            was_written, frames = generate_scene(out, flavour, split, plan, seed, width, height, options, pool)
            account(plan.frames, was_written, _scene_stats(frames or []))
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # no fork of a possibly threaded parent (cv2, torch)
        job_args = [(out, flavour, split, plan, int(seed), int(width), int(height), options) for plan in plans]
        with cf.ProcessPoolExecutor(max_workers=int(jobs), mp_context=ctx) as ex:
            for n, was_written, scene_stats in ex.map(_scene_job, job_args):
                account(n, was_written, scene_stats)
    seconds = time.perf_counter() - t0
    summary = {
        "out_dir": str(out), "flavour": flavour, "split": split, "seed": int(seed), "width": int(width),
        "height": int(height), "num_images": int(num_images), "num_scenes": len(plans),
        "images_written": written, "images_skipped": skipped, "seconds": round(seconds, 3),
        "images_per_second": round(written / seconds, 3) if written and seconds > 0 else None,
        "visible_instances_written": {("distractor" if c == 0 else NOCS.class_name(c)): int(stats[c])
                                      for c in range(NOCS.num_classes + 1)},
        "mugs_written": int(stats[-2]), "mugs_handle_hidden": int(stats[-1]),
        "image_root": _IMAGE_ROOT[(flavour, split)], "model_root": _MODEL_ROOT[(flavour, split)],
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.__dict__.items()},
    }
    write_json_atomic(out / f"synthetic_{flavour}_{split}.json", summary)
    return summary


def options_from_params(synthetic: Mapping[str, Any]) -> dict[str, Any]:
    """SceneOptions keyword arguments from the ``data.synthetic`` params section."""
    return {k: synthetic[k] for k in SceneOptions.__dataclass_fields__ if k in synthetic}


__all__ = [
    "FLAVOURS", "SPLITS", "SceneOptions", "Mesh", "Model", "ModelPool", "SceneLayout", "PlacedObject",
    "InstanceGT", "RenderedFrame", "Raster", "rasterize", "render_frame", "render_frames", "render_scene", "render_scene_frames",
    "sample_layout",
    "build_model", "model_name", "flavour_intrinsics", "generate_dataset", "generate_scene", "plan_scenes",
    "encode_color", "encode_mask", "decode_mask", "encode_coord", "decode_coord", "encode_depth_real",
    "encode_depth_camera", "decode_depth", "gt_record", "meta_lines", "write_model", "options_from_params",
    "lathe", "box", "sweep_tube", "look_at", "scene_rng",
]
