# DVC pipeline of the YOPO study. Snakemake (Snakefile, workflow/rules/) is the execution graph;
# DVC versions data indices, checkpoints and results, and drives experiments:
#   dvc repro synthetic                      the embedded CPU default (synthetic data, tiny model)
#   dvc repro                                every paper table (downloads REAL275/CAMERA25/HouseCat6D, GPUs)
#   dvc exp run synthetic -S loss.depth=5    an ablation as an experiment; dvc metrics diff / dvc exp show
# Every stage is ONE Snakemake call on the stage's final targets (targets first on the command line);
# Snakemake decides inside which jobs are out of date. Each file is an out of exactly one stage
# (checkpoints shared by two tables belong to the first and are deps of the second). Checkpoints
# (model.pt) and training curves are `persist: true` (not deleted before a run, so an interrupted
# training resumes and Snakemake only re-runs what params changed) and cached (pushable with dvc push).
# After `dvc pull` / `dvc checkout`, run `snakemake <targets> --touch` once so that restored files
# are not older than their inputs for Snakemake (DVC does not keep mtimes).

stages:
  data_synthetic:
    desc: "Synthetic REAL-like and CAMERA-like datasets through download/extract/prepare (offline)"
    cmd: snakemake data_synthetic --profile workflow/profiles/local
    deps:
      - yopo/data
      - yopo/io.py
      - yopo/geometry
      - yopo/categories.py
      - yopo/config.py
      - yopo/cli.py
      - yopo/commands/prepare.py
      - yopo/commands/download.py
      - yopo/commands/__init__.py
      - workflow/schemas/params.schema.yaml
      - workflow/rules/data.smk
      - yopo/commands/synth.py
    params:
      - data.synthetic
      - data.prepare
    outs:
      - results/index/synthetic_camera_train
      - results/index/synthetic_real_train
      - results/index/synthetic_real_test

  synthetic:
    desc: "Embedded default: tiny YOPO on synthetic data, CPU, <= 20 min on 2 cores (joint, RFT, predict, evaluate, table)"
    cmd: snakemake results/synthetic_tiny.json results/synthetic_tiny_joint.json tables/synthetic.md --profile workflow/profiles/local --cores 2
    deps:
      - Snakefile
      - workflow
      - yopo
      - results/index/synthetic_camera_train
      - results/index/synthetic_real_train
      - results/index/synthetic_real_test
    params:
      - seed
      - data.loader
      - model
      - matcher
      - loss
      - train
      - finetune
      - distributed
      - evaluation
      - workflow
      - variants
    outs:
      - results/runs/synthetic/tiny/base/joint/model.pt:
          persist: true
      - results/runs/synthetic/tiny/base/rft/model.pt:
          persist: true
      - tables/synthetic.md
    metrics:
      - results/synthetic_tiny.json
      - results/synthetic_tiny_joint.json
    plots:
      - results/runs/synthetic/tiny/base/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/synthetic/tiny/base/rft/metrics/train.tsv:
          x: step
          y: loss
          persist: true

  data_nocs:
    desc: "CAMERA25 and REAL275 train/test indices (downloads the NOCS archives)"
    cmd: snakemake data_nocs --profile workflow/profiles/local
    deps:
      - yopo/data
      - yopo/io.py
      - yopo/geometry
      - yopo/categories.py
      - yopo/config.py
      - yopo/cli.py
      - yopo/commands/prepare.py
      - yopo/commands/download.py
      - yopo/commands/__init__.py
      - workflow/schemas/params.schema.yaml
      - workflow/rules/data.smk
      - workflow/sources.yaml
    params:
      - data.prepare
    outs:
      - results/index/camera25_train
      - results/index/camera25_test
      - results/index/real275_train
      - results/index/real275_test

  data_housecat6d:
    desc: "HouseCat6D train/test indices (archives placed by hand, see workflow/sources.yaml)"
    cmd: snakemake data_housecat6d --profile workflow/profiles/local
    deps:
      - yopo/data
      - yopo/io.py
      - yopo/geometry
      - yopo/categories.py
      - yopo/config.py
      - yopo/cli.py
      - yopo/commands/prepare.py
      - yopo/commands/download.py
      - yopo/commands/__init__.py
      - workflow/schemas/params.schema.yaml
      - workflow/rules/data.smk
      - workflow/sources.yaml
    params:
      - data.prepare
    outs:
      - results/index/housecat6d_train
      - results/index/housecat6d_test

  init:
    desc: "COCO-DINO initialisation of the R50 and Swin-L models (downloads / verifies the DINO checkpoints)"
    cmd: snakemake results/init/r50_nocs_init.pth results/init/swinl_nocs_init.pth results/init/swinl_housecat_init.pth --profile workflow/profiles/local
    deps:
      - yopo/model
      - yopo/io.py
      - yopo/categories.py
      - yopo/config.py
      - yopo/cli.py
      - yopo/commands/init.py
      - yopo/commands/__init__.py
      - workflow/schemas/params.schema.yaml
      - workflow/rules/common.smk
      - workflow/rules/init.smk
    params:
      - seed
      - model
      - variants.swinl
    outs:
      - results/init/r50_nocs_init.pth
      - results/init/r50_nocs_init.json
      - results/init/swinl_nocs_init.pth
      - results/init/swinl_nocs_init.json
      - results/init/swinl_housecat_init.pth
      - results/init/swinl_housecat_init.json

  table2_comparison:
    desc: "Table 2: YOPO R50 / Swin-L on CAMERA25 and REAL275 (joint, + RFT = Swin-L*)"
    cmd: snakemake tables/table2_comparison.md --profile workflow/profiles/local
    deps:
      - Snakefile
      - workflow
      - yopo
      - results/index/camera25_train
      - results/index/camera25_test
      - results/index/real275_train
      - results/index/real275_test
      - results/init/r50_nocs_init.pth
      - results/init/swinl_nocs_init.pth
    params:
      - seed
      - data.loader
      - model
      - matcher
      - loss
      - train
      - finetune
      - distributed
      - evaluation
      - workflow
      - variants
    outs:
      - results/runs/nocs/r50/base/joint/model.pt:
          persist: true
      - results/runs/nocs/swinl/base/joint/model.pt:
          persist: true
      - results/runs/nocs/swinl/base/rft/model.pt:
          persist: true
      - tables/table2_comparison.md
      - tables/table2_comparison.csv
      - tables/table2_comparison.tex
    metrics:
      - results/camera25_r50.json
      - results/camera25_swinl.json
      - results/real275_r50_joint.json
      - results/real275_swinl_joint.json
      - results/real275_swinl.json
    plots:
      - results/runs/nocs/r50/base/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/swinl/base/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/swinl/base/rft/metrics/train.tsv:
          x: step
          y: loss
          persist: true

  table3_components:
    desc: "Table 3: component ablation (BC, Aug, CW, WS, RFT) on REAL275"
    cmd: snakemake tables/table3_components.md --profile workflow/profiles/local
    deps:
      - Snakefile
      - workflow
      - yopo
      - results/index/camera25_train
      - results/index/real275_train
      - results/index/real275_test
      - results/init/r50_nocs_init.pth
      - results/init/swinl_nocs_init.pth
    params:
      - seed
      - data.loader
      - model
      - matcher
      - loss
      - train
      - finetune
      - distributed
      - evaluation
      - workflow
      - variants
    outs:
      - results/runs/nocs/r50/t3_r50_baseline/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw_ws/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug_ws/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t3_r50_final/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t3_r50_final/rft/model.pt:
          persist: true
      - results/runs/nocs/swinl/t3_swinl_final/joint/model.pt:
          persist: true
      - results/runs/nocs/swinl/t3_swinl_final/rft/model.pt:
          persist: true
      - tables/table3_components.md
      - tables/table3_components.csv
      - tables/table3_components.tex
    metrics:
      - results/ablation/table3_components/t3_r50_baseline.json
      - results/ablation/table3_components/t3_r50_bc_center.json
      - results/ablation/table3_components/t3_r50_bc_center_aug.json
      - results/ablation/table3_components/t3_r50_bc_center_aug_cw.json
      - results/ablation/table3_components/t3_r50_bc_center_aug_ws.json
      - results/ablation/table3_components/t3_r50_bc_center_aug_cw_ws.json
      - results/ablation/table3_components/t3_r50_final.json
      - results/ablation/table3_components/t3_r50_final_rft.json
      - results/ablation/table3_components/t3_swinl_final.json
      - results/ablation/table3_components/t3_swinl_final_rft.json
    plots:
      - results/runs/nocs/r50/t3_r50_baseline/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw_ws/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t3_r50_bc_center_aug_ws/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t3_r50_final/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t3_r50_final/rft/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/swinl/t3_swinl_final/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/swinl/t3_swinl_final/rft/metrics/train.tsv:
          x: step
          y: loss
          persist: true

  table4_matching:
    desc: "Table 4: 3D-aware matching cost and loss weights"
    cmd: snakemake tables/table4_matching.md --profile workflow/profiles/local
    deps:
      - Snakefile
      - workflow
      - yopo
      - results/index/camera25_train
      - results/index/real275_train
      - results/index/real275_test
      - results/init/r50_nocs_init.pth
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw/joint/model.pt
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw_ws/joint/model.pt
    params:
      - seed
      - data.loader
      - model
      - matcher
      - loss
      - train
      - finetune
      - distributed
      - evaluation
      - workflow
      - variants
    outs:
      - results/runs/nocs/r50/t4_r50_mc_off_rot5_depth50_scale50/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t4_r50_mc_on_rot5_depth50_scale5/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t4_r50_mc_on_rot5_depth5_scale5/joint/model.pt:
          persist: true
      - tables/table4_matching.md
      - tables/table4_matching.csv
      - tables/table4_matching.tex
    metrics:
      - results/ablation/table4_matching/t4_r50_mc_off_rot5_depth5_scale5.json
      - results/ablation/table4_matching/t4_r50_mc_on_rot5_depth5_scale5.json
      - results/ablation/table4_matching/t4_r50_mc_off_rot5_depth50_scale50.json
      - results/ablation/table4_matching/t4_r50_mc_on_rot5_depth50_scale5.json
      - results/ablation/table4_matching/t4_r50_mc_on_rot5_depth50_scale50.json
    plots:
      - results/runs/nocs/r50/t4_r50_mc_off_rot5_depth50_scale50/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t4_r50_mc_on_rot5_depth50_scale5/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t4_r50_mc_on_rot5_depth5_scale5/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true

  table5_box_conditioning:
    desc: "Table 5: box-conditioned heads"
    cmd: snakemake tables/table5_box_conditioning.md --profile workflow/profiles/local
    deps:
      - Snakefile
      - workflow
      - yopo
      - results/index/camera25_train
      - results/index/real275_train
      - results/index/real275_test
      - results/init/r50_nocs_init.pth
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw_ws/joint/model.pt
      - results/runs/nocs/r50/t3_r50_final/joint/model.pt
    params:
      - seed
      - data.loader
      - model
      - matcher
      - loss
      - train
      - finetune
      - distributed
      - evaluation
      - workflow
      - variants
    outs:
      - results/runs/nocs/r50/t5_r50_bc_all/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_rot/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_rot_z/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_size/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_size_z/joint/model.pt:
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_none/joint/model.pt:
          persist: true
      - tables/table5_box_conditioning.md
      - tables/table5_box_conditioning.csv
      - tables/table5_box_conditioning.tex
    metrics:
      - results/ablation/table5_box_conditioning/t5_r50_bc_none.json
      - results/ablation/table5_box_conditioning/t5_r50_bc_center.json
      - results/ablation/table5_box_conditioning/t5_r50_bc_center_rot.json
      - results/ablation/table5_box_conditioning/t5_r50_bc_center_size.json
      - results/ablation/table5_box_conditioning/t5_r50_bc_center_z.json
      - results/ablation/table5_box_conditioning/t5_r50_bc_center_rot_z.json
      - results/ablation/table5_box_conditioning/t5_r50_bc_center_size_z.json
      - results/ablation/table5_box_conditioning/t5_r50_bc_all.json
    plots:
      - results/runs/nocs/r50/t5_r50_bc_all/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_rot/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_rot_z/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_size/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_center_size_z/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/r50/t5_r50_bc_none/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true

  table6_box_supervision:
    desc: "Table 6: direct 2D boxes vs projected cuboids"
    cmd: snakemake tables/table6_box_supervision.md --profile workflow/profiles/local
    deps:
      - Snakefile
      - workflow
      - yopo
      - results/index/camera25_train
      - results/index/real275_train
      - results/index/real275_test
      - results/init/r50_nocs_init.pth
      - results/init/swinl_nocs_init.pth
      - results/runs/nocs/r50/t3_r50_bc_center_aug_cw_ws/joint/model.pt
    params:
      - seed
      - data.loader
      - model
      - matcher
      - loss
      - train
      - finetune
      - distributed
      - evaluation
      - workflow
      - variants
    outs:
      - results/runs/nocs/r50/t6_r50_projected/joint/model.pt:
          persist: true
      - results/runs/nocs/swinl/t6_swinl_direct/joint/model.pt:
          persist: true
      - results/runs/nocs/swinl/t6_swinl_projected/joint/model.pt:
          persist: true
      - tables/table6_box_supervision.md
      - tables/table6_box_supervision.csv
      - tables/table6_box_supervision.tex
    metrics:
      - results/ablation/table6_box_supervision/t6_r50_direct.json
      - results/ablation/table6_box_supervision/t6_r50_projected.json
      - results/ablation/table6_box_supervision/t6_swinl_direct.json
      - results/ablation/table6_box_supervision/t6_swinl_projected.json
    plots:
      - results/runs/nocs/r50/t6_r50_projected/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/swinl/t6_swinl_direct/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true
      - results/runs/nocs/swinl/t6_swinl_projected/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true

  table7_rgbd_housecat:
    desc: "Table 7: REAL275 and HouseCat6D (HouseCat6D training, lr 2e-4)"
    cmd: snakemake tables/table7_rgbd_housecat.md --profile workflow/profiles/local
    deps:
      - Snakefile
      - workflow
      - yopo
      - results/index/housecat6d_train
      - results/index/housecat6d_test
      - results/index/camera25_train
      - results/index/real275_train
      - results/index/real275_test
      - results/init/swinl_housecat_init.pth
      - results/runs/nocs/swinl/base/joint/model.pt
      - results/runs/nocs/swinl/base/rft/model.pt
      - results/real275_swinl.json
    params:
      - seed
      - data.loader
      - model
      - matcher
      - loss
      - train
      - finetune
      - distributed
      - evaluation
      - workflow
      - variants
    outs:
      - results/runs/housecat6d/swinl/base/joint/model.pt:
          persist: true
      - tables/table7_rgbd_housecat.md
      - tables/table7_rgbd_housecat.csv
      - tables/table7_rgbd_housecat.tex
    metrics:
      - results/housecat6d_swinl.json
    plots:
      - results/runs/housecat6d/swinl/base/joint/metrics/train.tsv:
          x: step
          y: loss
          persist: true

  inference_time:
    desc: "Inference-time breakdown (backbone, transformer, pose head; ms/img, FPS) for R50 and Swin-L (GPU)"
    cmd: snakemake tables/inference_time.md --profile workflow/profiles/local
    deps:
      - Snakefile
      - workflow
      - yopo
    params:
      # what the bench rule reads (workflow/rules/bench.smk, bench_config in common.smk): the
      # network (model), its timed post-processing (the whole evaluation section, as Snakemake
      # tracks it), the timing settings and each backbone's variant
      - model
      - evaluation
      - workflow.bench
      - workflow.backbones.r50.variant
      - workflow.backbones.swinl.variant
      - variants.swinl
    outs:
      - tables/inference_time.md
      - tables/inference_time.csv
      - tables/inference_time.tex
    metrics:
      - results/bench/inference_r50.json
      - results/bench/inference_swinl.json
