"""Exactness of the 9D augmentation: the labelled cuboid follows the augmented pixels."""

from __future__ import annotations

import numpy as np
import pytest

from nocs_fixture import H, W, Obj, render
from yopo.categories import REAL_INTRINSICS, intrinsics_matrix
from yopo.data.transforms import AugmentConfig, Sample, augment, hflip, resize, translate
from yopo.geometry.boxes import mask_to_box
from yopo.geometry.cuboids import projected_box, projected_corners
from yopo.geometry.rotations import is_rotation, rot_x, rot_y

K = intrinsics_matrix(*REAL_INTRINSICS)


def _sample(seed=0, classes=(6, 5, 3)):
    rng = np.random.default_rng(seed)
    objs = []
    for k, c in enumerate(classes):
        e = rng.uniform(0.4, 1.0, 3)
        e /= np.linalg.norm(e)
        objs.append(Obj(k + 1, c, f"m{k}", e, float(rng.uniform(0.15, 0.25)),
                        rot_y(rng.uniform(-3, 3)) @ rot_x(rng.uniform(0.3, 0.9)),
                        np.array([-0.2 + 0.2 * k, rng.uniform(-0.05, 0.05), rng.uniform(0.7, 0.9)])))
    mask, _, _ = render(objs, K)
    image = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    R = np.stack([o.R for o in objs])
    t = np.stack([o.t for o in objs])
    size = np.stack([o.s * o.extents for o in objs])
    boxes = np.stack([mask_to_box(mask == o.inst_id) for o in objs])
    return Sample(image, K.copy(), "nocs", np.array(classes), R, t, size, boxes,
                  projected_box(R, t, size, K) + 0.5, mask, np.array([o.inst_id for o in objs])), objs


def _check_mask_boxes(s: Sample, ids, tol=2.0):
    for k, inst in enumerate(ids):
        m = s.mask == inst
        assert m.any()
        mb = mask_to_box(m)
        assert np.array_equal(mb, s.box_direct[k])  # direct box follows the mask exactly
        proj = projected_box(s.R[k], s.t[k], s.size[k], s.K) + 0.5  # cuboid of the NEW labels
        inside = (proj[0] > 0) & (proj[1] > 0) & (proj[2] < s.width) & (proj[3] < s.height)
        if inside:
            assert np.abs(proj - mb).max() < tol
            assert np.allclose(proj, s.box_projected[k])


def test_hflip_exact():
    s, objs = _sample()
    f = hflip(s)
    assert is_rotation(f.R).all()
    c0 = projected_corners(s.R, s.t, s.size, s.K)
    c1 = projected_corners(f.R, f.t, f.size, f.K)
    # the same physical corners, mirrored: u' = W - 1 - u (corner order may permute under M_c)
    mirrored = np.concatenate([W - 1 - c0[..., :1], c0[..., 1:]], -1)
    for k in range(len(objs)):
        a = np.sort(mirrored[k].round(9).view("f8,f8"), axis=0)
        b = np.sort(c1[k].round(9).view("f8,f8"), axis=0)
        assert np.allclose(a.view("f8"), b.view("f8"), atol=1e-6)
    _check_mask_boxes(f, [o.inst_id for o in objs])
    ff = hflip(f)
    assert np.allclose(ff.R, s.R) and np.allclose(ff.t, s.t) and np.allclose(ff.K, s.K)
    assert np.array_equal(ff.image, s.image)


def test_hflip_canonical_frames():
    s, _ = _sample(classes=(6, 5, 1))
    f = hflip(s)
    M = np.diag([-1.0, 1, 1])
    # mug (class 6): mirrored about its own z, so the handle axis +x maps to the mirrored handle direction
    assert np.allclose(f.R[0][:, 0], M @ s.R[0][:, 0])
    assert np.allclose(f.R[0][:, 2], -(M @ s.R[0][:, 2]))
    # laptop/bottle: mirrored about their own x; the up axis y is the mirrored up axis in all cases
    for k in (1, 2):
        assert np.allclose(f.R[k][:, 0], -(M @ s.R[k][:, 0]))
    assert np.allclose(f.R[:, :, 1], s.R[:, :, 1] @ M.T)


@pytest.mark.parametrize("dx,dy", [(17, -9), (-32, 25), (0, 0), (-200, 0), (-260, 0)])
def test_translate_exact(dx, dy):
    s, objs = _sample()
    tr, vis = translate(s, dx, dy)
    assert np.array_equal(tr.R, s.R) and np.array_equal(tr.t, s.t)
    c0 = projected_corners(s.R, s.t, s.size, s.K)
    c1 = projected_corners(tr.R, tr.t, tr.size, tr.K)
    assert np.allclose(c1, c0 + np.array([dx, dy]), atol=1e-9)
    ids = [o.inst_id for o, v in zip(objs, vis) if v]
    from yopo.data.transforms import select

    kept = select(tr, vis)
    for k, inst in enumerate(ids):
        assert np.array_equal(mask_to_box(kept.mask == inst), kept.box_direct[k])
    if dx == -260:
        assert not vis[0] and vis[1:].all()
    elif dx == -200:
        assert vis.all() and kept.box_direct[0, 0] == 0  # cut by the border: box of the visible part
    else:
        _check_mask_boxes(tr, [o.inst_id for o in objs])


def test_resize_exact():
    s, objs = _sample()
    r = resize(s, 320, 240)
    c0 = projected_corners(s.R, s.t, s.size, s.K)
    c1 = projected_corners(r.R, r.t, r.size, r.K)
    assert np.allclose(c1, 0.5 * (c0 + 0.5) - 0.5, atol=1e-9)
    assert np.allclose(r.box_direct, s.box_direct / 2)
    for k, o in enumerate(objs):
        mb = mask_to_box(r.mask == o.inst_id)
        assert np.abs(mb - r.box_direct[k]).max() <= 1.0


def test_augment_random_draws_keep_labels_exact():
    s, objs = _sample(seed=5)
    cfg = AugmentConfig(True, 0.5, 32)
    flips = 0
    for seed in range(12):
        a, keep = augment(s, cfg, np.random.default_rng(seed))
        flips += not np.allclose(a.R, s.R[keep])
        assert is_rotation(a.R).all()
        _check_mask_boxes(a, [objs[i].inst_id for i in keep])
    assert 0 < flips < 12
    off = augment(s, AugmentConfig(False, 0.5, 32), np.random.default_rng(0))[0]
    assert off is s


def test_multiscale_resize_updates_K():
    from yopo.data.transforms import multiscale_size

    assert multiscale_size(640, 480, 512, 1333) == (683, 512)
    assert multiscale_size(1096, 852, 800, 1000) == (1000, 777)
    s, objs = _sample(seed=2)
    cfg = AugmentConfig(True, 0.0, 0, (240, 360))
    sizes = set()
    for seed in range(6):
        a, keep = augment(s, cfg, np.random.default_rng(seed))
        sizes.add(a.image.shape[:2])
        sx = a.width / s.width
        c0 = projected_corners(s.R, s.t, s.size, s.K)
        c1 = projected_corners(a.R, a.t, a.size, a.K)
        assert np.allclose(c1[..., 0], sx * (c0[..., 0] + 0.5) - 0.5, atol=1e-9)
    assert sizes == {(240, 320), (360, 480)}


def test_mask_decoded_only_for_cut_objects():
    s, objs = _sample(seed=3)
    bare = Sample(s.image, s.K, s.category_set, s.class_id, s.R, s.t, s.size, s.box_direct, s.box_projected,
                  None, s.instance_id)
    calls = []

    def loader():
        calls.append(1)
        return s.mask

    for seed in range(10):
        augment(bare, AugmentConfig(True, 0.5, 32, exact_cut_boxes=False), np.random.default_rng(seed), loader)
    assert not calls
    # a shift that cuts object 0 at the left border: exact mode decodes the mask once and gets the visible box
    from yopo.data import transforms

    cfg = AugmentConfig(True, 0.0, 400)
    for seed in range(40):
        rng = np.random.default_rng(seed)
        a, keep = transforms.augment(bare, cfg, rng, loader)
        if calls:
            break
    assert calls and a.mask is not None
    for k, i in enumerate(keep):
        assert np.array_equal(mask_to_box(a.mask == objs[i].inst_id), a.box_direct[k])
