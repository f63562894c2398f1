"""The paper's published numbers (YOPO, arXiv LaTeX in shared/seeds), one source of truth.

All values are mAP in percent as printed; ``None`` is a "-" cell. Metric keys are those of
the metrics JSON (:data:`yopo.evaluation.nocs_metrics.METRIC_NAMES`). Ablation rows are
keyed by the variant names of ``params.yaml`` (``variants:``), so a row, its configuration
and its result file share one name. Baselines are quoted as the paper prints them; the paper
does not say which evaluation code produced each (``nocs_protocol.md`` §4: LaPose and
GIVEPose use the ``strict`` code, DMSR/MonoDiff9D the ``nocs`` one).
"""

from __future__ import annotations

T2_METRICS = ("IoU50", "IoU75", "10cm", "10deg", "10deg10cm")


def _row(*vals):
    return dict(zip(T2_METRICS, vals))


#: Table 2 (paper "Comparison on the CAMERA25 and REAL275 datasets"), per dataset.
TABLE2: dict[str, dict[str, dict[str, float | None]]] = {
    "CAMERA25": {
        "Synthesis (ECCV 2020)": _row(None, None, None, None, None),
        "MSOS (RA-L 2021)": _row(32.4, 5.1, 29.7, 60.8, 19.2),
        "CenterSnap-RGB (ICRA 2022)": _row(None, None, None, None, None),
        "OLD-Net (ECCV 2022)": _row(32.1, 5.4, 30.1, 74.0, 23.4),
        "FAP-Net (ICRA 2024)": _row(39.2, 6.7, 36.0, 80.4, 29.8),
        "DMSR (ICRA 2024)": _row(34.6, 6.5, 32.3, 81.4, 27.4),
        "LaPose (ECCV 2024)": _row(None, None, None, None, None),
        "MonoDiff9D (ICRA 2025)": _row(35.2, 6.7, 33.6, 80.1, 28.2),
        "DA-Pose (RA-L 2025)": _row(41.4, 6.1, 40.5, 60.8, 24.6),
        "GIVEPose (CVPR 2025)": _row(None, None, None, None, None),
        "YOPO R50": _row(41.4, 7.9, 36.3, 78.2, 30.1),
        "YOPO Swin-L": _row(46.6, 11.8, 43.1, 88.7, 38.7),
        "YOPO Swin-L*": _row(None, None, None, None, None),
    },
    "REAL275": {
        "Synthesis (ECCV 2020)": _row(None, None, 34.0, 14.2, 4.8),
        "MSOS (RA-L 2021)": _row(23.4, 3.0, 39.5, 29.2, 9.6),
        "CenterSnap-RGB (ICRA 2022)": _row(31.5, None, None, None, 30.1),
        "OLD-Net (ECCV 2022)": _row(25.4, 1.9, 38.9, 37.0, 9.8),
        "FAP-Net (ICRA 2024)": _row(36.8, 5.2, 49.7, 49.6, 24.5),
        "DMSR (ICRA 2024)": _row(28.3, 6.1, 37.3, 59.5, 23.6),
        "LaPose (ECCV 2024)": _row(17.5, 2.6, 44.4, None, 30.5),
        "MonoDiff9D (ICRA 2025)": _row(31.5, 6.3, 41.0, 56.3, 25.7),
        "DA-Pose (RA-L 2025)": _row(28.1, 3.6, 45.8, 27.5, 13.4),
        "GIVEPose (CVPR 2025)": _row(20.1, None, 45.9, None, 34.2),
        "YOPO R50": _row(67.1, 16.6, 75.6, 54.0, 40.7),
        "YOPO Swin-L": _row(71.6, 16.4, 77.8, 69.6, 52.8),
        "YOPO Swin-L*": _row(79.6, 19.6, 84.4, 66.0, 54.1),
    },
}

#: Table 3 (component ablation on REAL275), keyed by params.yaml variant.
TABLE3: dict[str, dict[str, float]] = {
    "t3_r50_baseline": _row(51.2, 10.9, 58.0, 46.8, 26.1),
    "t3_r50_bc_center": _row(59.8, 10.9, 65.7, 33.3, 21.8),
    "t3_r50_bc_center_aug": _row(59.1, 11.0, 66.2, 55.7, 34.1),
    "t3_r50_bc_center_aug_cw": _row(55.7, 10.6, 59.7, 59.2, 33.5),
    "t3_r50_bc_center_aug_ws": _row(66.6, 11.8, 76.7, 54.9, 42.4),
    "t3_r50_bc_center_aug_cw_ws": _row(64.2, 16.7, 70.0, 54.1, 37.4),
    "t3_r50_final": _row(67.1, 16.6, 75.6, 54.0, 40.7),
    "t3_r50_final_rft": _row(71.1, 17.7, 77.6, 60.5, 46.6),
    "t3_swinl_final": _row(71.6, 16.4, 77.8, 69.6, 52.8),
    "t3_swinl_final_rft": _row(79.6, 19.6, 84.4, 66.0, 54.1),
}

#: Table 4 (3D-aware matching cost and loss weights, REAL275, R50, BC center).
TABLE4: dict[str, dict[str, float]] = {
    "t4_r50_mc_off_rot5_depth5_scale5": _row(55.7, 10.6, 59.7, 59.2, 33.5),
    "t4_r50_mc_on_rot5_depth5_scale5": _row(55.8, 8.9, 64.0, 56.7, 37.8),
    "t4_r50_mc_off_rot5_depth50_scale50": _row(67.3, 15.1, 71.9, 50.0, 35.0),
    "t4_r50_mc_on_rot5_depth50_scale5": _row(62.2, 13.7, 67.6, 60.5, 40.5),
    "t4_r50_mc_on_rot5_depth50_scale50": _row(64.2, 16.7, 70.0, 54.1, 37.4),
}

#: Table 5 (which heads are box-conditioned, REAL275, R50).
TABLE5: dict[str, dict[str, float]] = {
    "t5_r50_bc_none": _row(66.0, 12.5, 74.4, 52.1, 39.5),
    "t5_r50_bc_center": _row(64.2, 16.7, 70.0, 54.1, 37.4),
    "t5_r50_bc_center_rot": _row(64.3, 14.0, 74.8, 47.7, 36.3),
    "t5_r50_bc_center_size": _row(65.0, 11.9, 75.0, 52.1, 39.2),
    "t5_r50_bc_center_z": _row(67.1, 16.6, 75.6, 54.0, 40.7),
    "t5_r50_bc_center_rot_z": _row(70.9, 13.8, 79.0, 48.4, 39.1),
    "t5_r50_bc_center_size_z": _row(65.4, 14.2, 73.6, 49.2, 36.0),
    "t5_r50_bc_all": _row(67.6, 12.6, 75.8, 59.6, 47.2),
}

#: Table 6 (direct 2D box supervision vs projected cuboid boxes, REAL275, BC center).
TABLE6: dict[str, dict[str, float]] = {
    "t6_r50_direct": _row(64.2, 16.7, 70.0, 54.1, 37.4),
    "t6_r50_projected": _row(62.1, 15.2, 67.2, 57.4, 38.7),
    "t6_swinl_direct": _row(69.3, 14.7, 76.9, 65.6, 49.3),
    "t6_swinl_projected": _row(67.1, 15.8, 78.0, 67.9, 53.3),
}

T7_REAL_METRICS = ("IoU50", "IoU75", "5deg5cm", "10deg5cm", "10deg10cm")
T7_HOUSECAT_METRICS = ("IoU25", "IoU50", "5deg5cm", "10deg5cm", "10deg10cm")

#: Table 7 (RGB and RGB-D methods on REAL275 and HouseCat6D); rows "RGB-D | name" / "RGB | name".
TABLE7: dict[str, dict[str, dict[str, float | None]]] = {
    "REAL275": {
        "RGB-D | NOCS": dict(zip(T7_REAL_METRICS, (78.0, 30.1, 10.0, 25.2, None))),
        "RGB-D | GPV-Pose": dict(zip(T7_REAL_METRICS, (None, 64.4, 42.9, 73.3, None))),
        "RGB-D | AG-Pose": dict(zip(T7_REAL_METRICS, (83.7, 79.5, 61.7, 83.1, None))),
        "RGB-D | SpotPose": dict(zip(T7_REAL_METRICS, (84.1, 81.2, 64.8, 88.2, None))),
        "RGB | MonoDiff9D": dict(zip(T7_REAL_METRICS, (31.5, 6.3, 4.4, 9.6, 25.7))),
        "RGB | GIVEPose": dict(zip(T7_REAL_METRICS, (20.1, None, None, None, 34.2))),
        "RGB | YOPO (Ours)": dict(zip(T7_REAL_METRICS, (79.6, 19.6, 5.9, 26.7, 54.1))),
    },
    "HouseCat6D": {
        "RGB-D | NOCS": dict(zip(T7_HOUSECAT_METRICS, (50.0, 21.2, None, None, None))),
        "RGB-D | GPV-Pose": dict(zip(T7_HOUSECAT_METRICS, (74.9, 50.7, 4.6, 22.7, None))),
        "RGB-D | AG-Pose": dict(zip(T7_HOUSECAT_METRICS, (81.8, 62.5, 12.0, 35.8, None))),
        "RGB-D | SpotPose": dict(zip(T7_HOUSECAT_METRICS, (89.1, 77.0, 24.5, 54.8, None))),
        "RGB | YOPO (Ours)": dict(zip(T7_HOUSECAT_METRICS, (71.3, 34.8, 5.3, 22.1, 33.3))),
    },
}

#: Inference time (paper, "Inference Time & Bottleneck Analysis"; RTX A6000, ms per image).
INFERENCE_MS: dict[str, dict[str, float | None]] = {
    # the paper rounds its FPS ("~20", "~8"); the exact value is that of its ms per image
    "R50": {"total_ms": 49.7, "fps": 1000 / 49.7, "backbone_ms": 7.4, "transformer_ms": 33.1, "pose_head_ms": 9.1},
    "Swin-L": {"total_ms": 124.5, "fps": 1000 / 124.5, "backbone_ms": 49.1, "transformer_ms": 66.1, "pose_head_ms": 9.1},
}
INFERENCE_DEVICE = "RTX A6000 (paper)"

__all__ = ["T2_METRICS", "TABLE2", "TABLE3", "TABLE4", "TABLE5", "TABLE6", "TABLE7", "T7_REAL_METRICS",
           "T7_HOUSECAT_METRICS", "INFERENCE_MS", "INFERENCE_DEVICE"]
