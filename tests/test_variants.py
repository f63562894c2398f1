"""Every ablation row of the paper's Tables 3-6 is a params.yaml variant (issue 6 item 5); Table 7's
YOPO rows are the main runs."""

from __future__ import annotations

import pytest
import torch

from yopo.config import load_params
from yopo.model.pose_head import PoseHead
from yopo.model.yopo import pose_head_kwargs

TABLE_OF = {"t3": "table3_components", "t4": "table4_matching", "t5": "table5_box_conditioning", "t6": "table6_box_supervision"}


@pytest.fixture(scope="module")
def base():
    return load_params()  # also validates every variant


def _ablation_names(base):
    return sorted(n for n in base["variants"] if n[:3] in {"t3_", "t4_", "t5_", "t6_"})


def test_variants_cover_the_paper_tables(base):
    names = _ablation_names(base)
    counts = {k: sum(n.startswith(k + "_") for n in names) for k in ("t3", "t4", "t5", "t6")}
    assert counts == {"t3": 10, "t4": 5, "t5": 8, "t6": 4}
    for n in names:
        v = base["variants"][n]
        assert v.get("description") and v.get("row"), n
        if n[:2] in TABLE_OF:
            assert v["table"] == TABLE_OF[n[:2]], n
    try:
        from yopo.evaluation import paper_numbers as P
    except ImportError:
        return
    for table in (P.TABLE3, P.TABLE4, P.TABLE5, P.TABLE6):
        assert set(table) <= set(names)


def _switches(p):
    return (
        tuple(sorted(p["model"]["pose_head"]["box_conditioning"])), p["train"]["augment"]["enabled"],
        p["model"]["pose_head"]["class_wise"], p["matcher"]["use_3d_costs"],
        (p["loss"]["rot"], p["loss"]["depth"], p["loss"]["scale"]), p["data"]["loader"]["box_source"],
        p["model"]["backbone"],
    )


def test_rows_set_the_papers_switches(base):
    def sw(name):
        return _switches(load_params(variant=name, validate_variants=False))

    ws_off, ws_on = (False, (5.0, 5.0, 5.0)), (True, (5.0, 50.0, 50.0))
    assert sw("t3_r50_baseline") == ((), False, False, *ws_off, "direct", "r50")
    assert sw("t3_r50_bc_center") == (("center",), False, False, *ws_off, "direct", "r50")
    assert sw("t3_r50_bc_center_aug_cw") == (("center",), True, True, *ws_off, "direct", "r50")
    assert sw("t3_r50_bc_center_aug_ws") == (("center",), True, False, *ws_on, "direct", "r50")
    assert sw("t3_r50_final") == (("center", "z"), True, True, *ws_on, "direct", "r50")
    assert sw("t3_swinl_final")[-1] == "swinl"
    assert base["variants"]["t3_r50_final_rft"]["stage"] == "rft"
    assert sw("t4_r50_mc_on_rot5_depth50_scale5")[3:5] == (True, (5.0, 50.0, 5.0))
    assert sw("t4_r50_mc_off_rot5_depth50_scale50")[3:5] == (False, (5.0, 50.0, 50.0))
    assert sw("t5_r50_bc_all")[0] == ("center", "rot", "size", "z")
    assert sw("t5_r50_bc_none")[0] == ()
    assert sw("t6_r50_projected")[-2:] == ("projected", "r50")
    assert sw("t6_swinl_direct")[-2:] == ("direct", "swinl")
    # rows that are the same paper run have identical switches
    for n in _ablation_names(base):
        other = base["variants"][n].get("same_as")
        if other:
            assert sw(n) == sw(other), (n, other)


@pytest.mark.parametrize("row", ["t3_r50_baseline", "t5_r50_bc_center_rot_z", "t5_r50_bc_all", "t3_r50_bc_center_aug_ws"])
def test_row_builds_the_head_it_names(row):
    p = load_params(variant=f"tiny+{row}", validate_variants=False)
    assert p["model"]["backbone"] == "resnet_tiny"  # R50 rows keep the base backbone, so tiny+row runs on CPU
    head = PoseHead(16, 6, **pose_head_kwargs(p["model"]["pose_head"]))
    bc = set(p["model"]["pose_head"]["box_conditioning"])
    for name, mlp in (("center", head.center), ("z", head.depth), ("rot", head.rot), ("size", head.size)):
        assert mlp.layers[0].in_features == 16 + 4 * (name in bc)
    out = head(torch.randn(1, 2, 16), torch.rand(1, 2, 4), torch.eye(3)[None], torch.tensor([[48, 64]]))
    assert out["pred_rot"].shape[2] == (6 if p["model"]["pose_head"]["class_wise"] else 1)
