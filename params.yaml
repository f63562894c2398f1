# YOPO: every knob of the pipeline lives here (validated by workflow/schemas/params.schema.yaml).
# An ablation is an edit of this file, or a named entry of `variants:` below.
# Paper references: "YOPO" = Lee, Seo, Sim, "You Only Pose Once" (shared/seeds LaTeX source).

seed: 42

paths:                  # data and results are fixed for the workflow (its rules and dvc.yaml name them;
                        # it refuses other values): link them to another disk instead
  data: data            # downloaded archives (data/raw/) and extracted datasets
  resources: resources  # downloaded weights (COCO-DINO checkpoints)
  results: results      # everything the pipeline computes

# ----------------------------------------------------------------------------- data
data:
  prepare:
    max_box_width: 600        # SPD: reject an image if any mask box is wider (rendering error)
    max_box_height: 440       # ... or taller
    min_depth_pixels: 64      # SPD: drop instances with fewer valid depth pixels
    mug_convention: spd       # spd: mug origin on the symmetry axis (mug_meta) | nocs: original models
    broken_camera_val_mesh: dmsr   # dmsr: drop CAMERA-val images with bottle d3b53f56... | spd
    ransac_iterations: 128    # NOCS/SPD estimateSimilarityTransform (CAMERA-train Umeyama + RANSAC)
    ransac_inlier_fraction: 0.1   # inlier threshold as a fraction of the NOCS-map diameter
    seed: 42                  # RANSAC's sampling (per frame); apart from the training seed, so that
                              # a new training seed does not re-align CAMERA25 (hours)
  synthetic:
    seed: 0
    width: 640
    height: 480
    real: {train: 600, test: 96}     # REAL-like flavour (REAL intrinsics, uint16 depth)
    camera: {train: 200, test: 0}    # CAMERA-like flavour (CAMERA intrinsics, RG-encoded depth)
    min_objects: 1                   # NOCS-category objects per scene (inclusive range)
    max_objects: 6
    max_distractors: 2               # class-0 clutter objects per scene (0..max)
    frames_per_scene: 2              # REAL-like views per scene_k folder (CAMERA folders hold 10, the last one
                                     # fewer if camera.train/test is not a multiple of 10);
                                     # few views, many scenes: a held-out score that measures generalisation
    models_per_class: 16             # procedural model pool per category and split
    camera_distance: [0.3, 1.5]      # metres from the camera to the look-at point on the table
    camera_elevation_deg: [20, 70]   # viewing angle above the table plane
    azimuth_sweep_deg: 35            # camera azimuth spread around a scene's base azimuth
    handle_hidden_prob: 0.3          # a mug is turned with its handle away from the camera (~1/3 of mugs end up hidden)
    handle_visible_min_fraction: 0.1 # handle visible when >= this fraction of its silhouette shows
    depth_noise_mm: 0.0              # std (mm) of Gaussian noise on REAL-like depth files (0: exact); CAMERA-like
                                     # depth stays exact: it is rendered, as in the real CAMERA25
    color_noise_max: 3.0             # max std of colour pixel noise (8-bit units)
    png_compression: 1               # cv2 PNG level 0-9 (generator speed vs. disk)
  loader:
    box_source: direct        # direct: 2D box from the mask | projected: box of the projected 3D cuboid (Table 6)
    num_workers: 2
    cache_gb: 0               # keep decoded training images in memory after their first read, up to this many GB
                              # (0: off; 0.92 MB per 640x480 image); same batches, fewer PNG decodes;
                              # needs num_workers: 0 (the cache lives in the process that reads);
                              # a one-epoch stage (finetune.epochs: 1) reads each image once and skips it

# ----------------------------------------------------------------------------- model
model:
  backbone: r50               # r50 | swinl | resnet_tiny (CPU-sized, trained from scratch)
  num_classes: null           # null: the dataset's category count (6 NOCS, 10 HouseCat6D); 91 = COCO DINO
  num_feature_levels: 4       # 4 or 5 scales
  hidden_dim: 256
  nheads: 8
  enc_layers: 6
  dec_layers: 6
  dim_feedforward: 2048
  dropout: 0.0
  enc_n_points: 4
  dec_n_points: 4
  num_queries: 100            # YOPO reduces DINO's 900 queries to 100
  pe_temperature: 20          # image positional encoding temperature (IDEA DINO: 20)
  pe_offset: 0.0              # added to the PE's cumulative pixel counts (IDEA DINO: 0; detrex: -0.5 with temperature 10000)
  attn_impl: gather           # deformable-attention core: gather (fused, default) | grid_sample (reference formulation); numerically equal
  resnet_tiny:                # size of the from-scratch BasicBlock ResNet (backbone resnet_tiny only)
    layers: [1, 1, 1, 1]      # blocks per stage (strides 4, 8, 16, 32)
    widths: [16, 32, 64, 128] # channels per stage (multiples of 8: GroupNorm, 8 groups)
    stem_width: 16
  init:
    source: auto              # auto: official IDEA COCO-DINO of backbone/num_feature_levels (scratch for resnet_tiny) | scratch | a source of `python -m yopo init --list`
  dn:
    enabled: true
    number: 100               # IDEA DINO's dn_number: 2 x number >= 100 gives 2 x number // (2 x most GT of an image)
                              # groups (100: 16 groups at 6 objects); below that, 2 x number groups (30 -> 60 groups)
    label_noise_ratio: 0.5
    box_noise_scale: 1.0
  pose_head:
    enabled: true
    box_conditioning: [center, z]   # BC: any subset of center, z, rot, size (Table 5)
    class_wise: true                # CW: rotation and size outputs per class (Table 3)
    dn_pose_loss: true              # denoising queries also get pose losses (their GT is known)
    detach_box: true                # the box fed to BC and Eq. (c_norm) carries no pose-loss gradient
    depth_prior: 1.0                # initial depth (m) of every query (bias of the last depth layer)
    size_prior: [0.15, 0.15, 0.15]  # initial metric size (m) of every query (bias of the last size layer)

# ----------------------------------------------------------------------------- matching and losses
matcher:                      # Eq. (matching cost); defaults from the paper
  cost_class: 2.0
  cost_bbox: 5.0
  cost_giou: 2.0
  cost_trans: 5.0
  cost_rot: 2.0
  use_3d_costs: true          # MC: add the translation and rotation terms (Table 4)
  focal_alpha: 0.25

loss:                         # Eq. (L_total); defaults from the paper
  cls: 1.0
  bbox: 5.0
  giou: 2.0
  center2d: 5.0
  depth: 50.0
  rot: 5.0
  scale: 5.0
  focal_alpha: 0.25
  focal_gamma: 2.0
  interm_coef: 1.0            # multiplies every proposal-stage (encoder top-K) weight (DINO interm_loss_coef)

# ----------------------------------------------------------------------------- training
train:
  epochs: 12
  lr: 1.0e-4
  lr_backbone: 1.0e-5
  weight_decay: 1.0e-4        # AdamW (decoupled): w *= 1 - lr x wd, which rounds to 1 in float32 while lr x wd < ~3e-8
  clip_max_norm: 0.1
  adam_betas: [0.9, 0.999]    # AdamW's first and second moment decays (PyTorch's default, kept by DINO)
  optimizer_impl: auto        # AdamW kernel: auto (fused where torch has it: CPU, CUDA) | fused | foreach | for_loop;
                              # the same update with different rounding (fused on CPU: optimizer step 18 -> 2.5 ms, tiny step -10 %)
  lr_drop_epochs: [11]        # StepLR as DINO: x0.1 after epoch 11 of 12
  lr_gamma: 0.1
  global_batch_size: 16       # = batch_size_per_gpu x GPUs x accumulation steps
  batch_size_per_gpu: 4
  amp: true                   # autocast on CUDA in train.amp_dtype (CPU: see train.amp_cpu)
  input_size: null            # null: native resolution; [width, height] resizes (K scaled)
  augment:
    enabled: true             # Aug (Table 3): random pixel translations and horizontal flips
    hflip_prob: 0.5
    max_translate_px: 32
    multiscale: null          # null: off (paper) | DINO-style list of shorter sides, e.g. [480, 512, 544]; K scaled
    max_size: 1333            # longest side cap of multiscale (DINO)
    exact_cut_boxes: true     # true: box of an object cut by a translation = box of its visible mask pixels
                              # (decodes the mask for those images); false: the shifted box clipped (DETR crop)
  amp_dtype: bfloat16         # bfloat16 (no grad scaler) | float16 (with a GradScaler)
  amp_cpu: false              # bf16 autocast on CPU too (needs amp_dtype bfloat16): false | true | auto (on where the
                              # CPU has native bf16, AVX512-BF16 or AMX: on a Zen 5 host tiny's step 1.24x, its loop
                              # 1.03-1.31x faster; emulated elsewhere, 7x slower); off by default: float32 on every host
  lr_schedule: step           # step: DINO StepLR (lr_drop_epochs, lr_gamma) | cosine (to lr x min_lr_ratio) |
                              # wsd: constant, then linear from the first of lr_drop_epochs to lr x min_lr_ratio at the end
  min_lr_ratio: 0.0           # cosine and wsd: final lr as a fraction of lr
  warmup_steps: 0             # linear lr warm-up over the first optimizer steps (DINO: none)
  ema: {enabled: false, decay: 0.9997,   # DINO use_ema=False; model.pt holds the EMA weights when on
        load_at_drop: false}  # true: at each lr drop the trained weights are replaced by the EMA's (the optimizer
                              # state kept), so the low-lr phase starts from the average (Li et al. 2024's
                              # Switch EMA, at the drops only; docs/tiny_model.md: no gain on tiny)
  checkpoint_every_steps: 500 # plus one at every epoch end (checkpoints/last.pt, atomic)
  keep_checkpoint_steps: []   # also keep the checkpoints of these steps (checkpoints/step_N.pt), e.g. the step
                              # of an lr drop, to branch a paired ablation from it (yopo train --branch-from)
  log_every_steps: 20
  eval_every_epochs: 1        # held-out evaluation (--val-index) every N epochs; 0: only after the last
  eval_every_steps: 0         # ... and every N optimizer steps (learning curves); 0: off
  eval_max_images: null       # null: the whole held-out split
  max_minutes: null           # wall-clock training budget (the CPU demo); null: no limit
  budget_schedule: false      # with max_minutes: the lr schedule runs at the faster of steps and budget, so a
                              # budget-stopped run still gets its drops (then not bitwise reproducible: wall clock)
  pose_loss_warmup_steps: 0   # pose loss weights ramp from 0 to 1 over these optimizer steps (0: off, paper);
                              # lets a from-scratch detector find objects before the pose terms share its features
  pose_loss_warmup_start: 0   # optimizer steps of detection only (pose loss weights 0) before that ramp (0: off, paper)
  pose_loss_scale_before_drop: 1.0  # pose loss weights x this until the first lr drop (step schedule; 1.0: paper):
                              # below 1 the detector gets more of the shared trunk at the high lr
  dvclive: false              # also log with dvclive (Live(dvcyaml=False)) when it is installed

finetune:                     # RFT: fine-tuning on REAL275 from the joint checkpoint
  epochs: 12
  lr: 1.0e-4
  lr_backbone: 1.0e-5
  lr_drop_epochs: [11]
  warmup_steps: 0

distributed:
  gpus_per_node: 4
  nodes: 1
  find_unused_parameters: false   # DDP: set true only if some parameters get no gradient

# ----------------------------------------------------------------------------- evaluation
evaluation:
  protocol: nocs              # nocs (object-deformnet compute_mAP, headline) | strict (LaPose/GIVEPose) | housecat
  top_n: 100                  # predictions kept per image (changes pose mAP under the community protocol)
  score_threshold: 0.0         # predictions scored below are dropped before evaluation
  selection: pairs            # pairs: the top_n best (query, class) pairs (DINO PostProcess) | argmax: one per query
  nms_iou: null               # null: no NMS (paper: end-to-end, no post-processing) | a 2D IoU in (0, 1): greedy NMS
                              # (IDEA DINO nms_iou_threshold); removes the duplicates of an under-trained model
  nms_class_wise: false       # with nms_iou: suppress only within a class (DINO's NMS is class-agnostic)
  convention: auto            # RTs of community result pickles: auto | srt ([sR|t] + normalised scales) | metric
  viz_examples: 4             # images drawn (pred red / GT green cuboids) next to every evaluation
  viz_score_threshold: 0.3    # predictions drawn from this score
  bootstrap:                  # intervals of every reported mean over resampled test scenes (yopo.evaluation.bootstrap):
    resamples: 1000           # how far a reading would move with another draw of as many test scenes; 0: off
    level: 0.9                # the interval's coverage (its ends: the 5 and 95 % quantiles at 0.9)
    seed: 0                   # seed of the draws

# ----------------------------------------------------------------------------- workflow (Snakemake DAG)
# What each training run reads and how each test set is evaluated (workflow/rules/common.smk).
# Names in lists are index folders results/index/<name>/ built by workflow/rules/data.smk.
workflow:
  suites:                     # a training recipe: joint stage, then optional RFT stage
    nocs:                     # paper: 12 epochs on CAMERA25 + REAL275, then RFT on REAL275 (YOPO*)
      joint: [camera25_train, real275_train]
      finetune: [real275_train]
      val: real275_test       # monitored only (loss curves); the last checkpoint is evaluated
    housecat6d:               # paper: same schedule, lr 2e-4
      joint: [housecat6d_train]
      val: housecat6d_test
      variant: housecat6d
      categories: housecat    # K = 10 (class heads of its init); the default is nocs (K = 6)
    synthetic:                # the embedded CPU default
      joint: [synthetic_camera_train, synthetic_real_train]
      finetune: [synthetic_real_train]
      val: synthetic_real_test
      variant: synthetic_demo # time budget of the CPU demo
  test_sets:                  # results/<test set>_<backbone>.json evaluates the `final` stage
    real275: {index: real275_test, suite: nocs, protocol: nocs, final: rft}
    camera25: {index: camera25_test, suite: nocs, protocol: nocs, final: joint}
    housecat6d: {index: housecat6d_test, suite: housecat6d, protocol: housecat, final: joint}
    synthetic: {index: synthetic_real_test, suite: synthetic, protocol: nocs, final: rft}
  backbones:                  # backbone wildcard -> variant applied first; gpu: launch with torchrun
    r50: {variant: null, gpu: true, mem_mb: 64000, runtime_min: 2880}
    swinl: {variant: swinl, gpu: true, mem_mb: 96000, runtime_min: 5760}
    tiny: {variant: tiny, gpu: false, mem_mb: 4000, runtime_min: 60}
  ablation_test_set: real275  # results/ablation/<table>/<variant>.json: joint model on this test set
  viz_images: 4               # prediction PNGs drawn per evaluated model
  bench:                      # inference-time breakdown (paper: RTX A6000, R50 49.7 ms, Swin-L 124.5 ms)
    images: 100
    warmup: 10
    input_size: [640, 480]
    batch_size: 1

# ----------------------------------------------------------------------------- named variants
# Each variant is a set of overrides applied on top of the values above
# (`python -m yopo validate --variant NAME`, Snakemake wildcard {variant}).
variants:
  tiny:
    description: CPU-sized YOPO for the embedded synthetic default (same architecture, small widths)
    overrides:
      # small widths and depths; 2 sampling points per encoder head; the transformer reads strides
      # 16-128 (backbone C4, C5 + two stride-2 levels): 4x fewer encoder tokens than C3-C5 at 320x240
      model: {backbone: resnet_tiny, hidden_dim: 128, nheads: 4, enc_layers: 2, dec_layers: 3, dim_feedforward: 512,
              num_queries: 50, enc_n_points: 2, return_interm_indices: [2, 3]}
      # schedule knobs for learning from scratch in a CPU budget: batch 2 (more updates per image seen),
      # one lr for all parameters (the backbone is not pre-trained), short warm-up, the drop at 10/12 of the
      # epochs or of the time budget (budget_schedule); detection alone for the first 1000 steps, then the
      # pose losses ramped in over 1000 (from step 0 the pose terms slow the from-scratch detector), at half
      # weight until the lr drop, full weight after it
      train: {input_size: [320, 240], batch_size_per_gpu: 2, global_batch_size: 2, lr: 2.0e-4, lr_backbone: 2.0e-4,
              warmup_steps: 50, epochs: 12, lr_drop_epochs: [10], max_minutes: 18, budget_schedule: true,
              pose_loss_warmup_start: 1000, pose_loss_warmup_steps: 1000, pose_loss_scale_before_drop: 0.5,
              checkpoint_every_steps: 100, log_every_steps: 10, eval_every_epochs: 10}
      # load in the training process: on 2 cores, loader workers take CPU from the 2 compute threads (about
      # 1.2x the steps per minute without them, benchmarks/bench_loader_contention.py); the batches are the
      # same either way (per-sample seeded augmentation), so only the speed changes. Keep decoded images in
      # memory (the demo's 800 take about 1 GB with their masks): from the second epoch on a sample costs
      # 1.6 instead of 9.7 ms, the same batches again
      data: {loader: {num_workers: 0, cache_gb: 2}}
  swinl:
    description: Swin-L backbone (workflow backbone wildcard swinl; paper's YOPO Swin-L)
    overrides:
      model: {backbone: swinl}
  housecat6d:
    description: HouseCat6D schedule (paper, Experimental Settings - same schedule, lr twice the NOCS one)
    overrides:
      train: {lr: 2.0e-4}
  synthetic_demo:
    description: "Schedule of the embedded default (workflow suite synthetic, applied after tiny): joint 15 min + one RFT epoch, within the 20-minute training budget on 2 CPU cores"
    overrides:
      # joint stage 15 min (lr drop at 12.5 min); with RFT ~16.5 min of the 20-minute training budget
      train: {max_minutes: 15}
      # RFT continues at the dropped lr on the REAL-like images only
      finetune: {epochs: 1, lr: 2.0e-5, lr_backbone: 2.0e-5, lr_drop_epochs: []}
  tiny_batch4:
    description: "Batch 4 for tiny (apply after it: tiny+tiny_batch4); for longer runs on hosts where it buys images/s, not the demo default; docs/tiny_model.md, batch section"
    overrides:
      # Adam's square-root rule for the lr (sqrt(2) x tiny's 2e-4) and tiny's warm-ups kept in images, not
      # steps (half the steps at twice the batch). Where it makes 1.16-1.37x tiny's images/s on 2 cores it
      # is 2.5-7 points of IoU25 / 10cm ahead in four of five 20- and 60-minute joint runs (2.4-2.7
      # behind in the fifth; a sixth, an hour, level in IoU25 and 2.5 ahead in 10cm; a seventh, an hour
      # on a slower day, 7.2 / 2.8 below the sixth; an eighth, 56 min with the drop at a fixed step, 50.1 /
      # 47.8), and level in two demos and 5 behind in a third. In bf16 autocast (train.amp_cpu) on a Zen 5
      # host it makes 1.3x the images/s of tiny in bf16: 63.7 / 56.8 in an hour (docs/tiny_model.md)
      train: {batch_size_per_gpu: 4, global_batch_size: 4, lr: 2.8e-4, lr_backbone: 2.8e-4, warmup_steps: 25,
              pose_loss_warmup_start: 500, pose_loss_warmup_steps: 500}
  # ------------------------------------------------------------------- paper ablations (Tables 3-7)
  # One variant per table row (model II, issue 6). Every variant sets all the row's switches explicitly:
  #   BC = model.pose_head.box_conditioning, Aug = train.augment.enabled, CW = model.pose_head.class_wise,
  #   MC = matcher.use_3d_costs, lambda_rot/depth/scale = loss.rot/depth/scale, Box = data.loader.box_source,
  #   backbone = model.backbone (R50 rows keep the base r50), RFT = `stage: rft` (the run's REAL275 fine-tuning stage is evaluated).
  # WS (Table 3) = MC on + weights 5/50/50; WS off = MC off + 5/5/5: Table 3 rows 4 and 6 carry exactly
  # the numbers of Table 4 rows 1 and 5. The text's final weights (scale 5) are the base loss section; the
  # table chain (Table 3 row 6 = Table 4 row 5 = Table 5 row 2 = Table 6 R50 direct) used scale 50.
  # `same_as` names a variant with the identical configuration (the same paper run).
  t3_r50_baseline:
    description: "Table 3 row 1: no box conditioning, no augmentation, class-agnostic heads, uniform weights, 2D-only matching"
    table: table3_components
    row: "R50 | BC - | Aug x | CW x | WS x | RFT x"
    overrides:
      model: {pose_head: {box_conditioning: [], class_wise: false}}
      train: {augment: {enabled: false}}
      matcher: {use_3d_costs: false}
      loss: {rot: 5.0, depth: 5.0, scale: 5.0}
      data: {loader: {box_source: direct}}
  t3_r50_bc_center:
    description: "Table 3 row 2: + box-conditioned centre"
    table: table3_components
    row: "R50 | BC center | Aug x | CW x | WS x | RFT x"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: false}}
      train: {augment: {enabled: false}}
      matcher: {use_3d_costs: false}
      loss: {rot: 5.0, depth: 5.0, scale: 5.0}
      data: {loader: {box_source: direct}}
  t3_r50_bc_center_aug:
    description: "Table 3 row 3: + augmentation"
    table: table3_components
    row: "R50 | BC center | Aug v | CW x | WS x | RFT x"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: false}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: false}
      loss: {rot: 5.0, depth: 5.0, scale: 5.0}
      data: {loader: {box_source: direct}}
  t3_r50_bc_center_aug_cw:
    description: "Table 3 row 4: + class-wise heads (numbers = Table 4 row 1)"
    table: table3_components
    row: "R50 | BC center | Aug v | CW v | WS x | RFT x"
    same_as: t4_r50_mc_off_rot5_depth5_scale5
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: false}
      loss: {rot: 5.0, depth: 5.0, scale: 5.0}
      data: {loader: {box_source: direct}}
  t3_r50_bc_center_aug_ws:
    description: "Table 3 row 5: weight scaling without class-wise heads (WS = 3D matching + 5/50/50, as Table 3 row 6 = Table 4 row 5)"
    table: table3_components
    row: "R50 | BC center | Aug v | CW x | WS v | RFT x"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: false}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t3_r50_bc_center_aug_cw_ws:
    description: "Table 3 row 6: class-wise + weight scaling (numbers = Table 4 row 5, Table 5 row 2, Table 6 R50 direct)"
    table: table3_components
    row: "R50 | BC center | Aug v | CW v | WS v | RFT x"
    same_as: t4_r50_mc_on_rot5_depth50_scale50
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t3_r50_final:
    description: "Table 3 row 7 (shaded, Table 2 YOPO R50): box-conditioned centre and depth (numbers = Table 5 row 5)"
    table: table3_components
    row: "R50 | BC center, z | Aug v | CW v | WS v | RFT x"
    same_as: t5_r50_bc_center_z
    overrides:
      model: {pose_head: {box_conditioning: [center, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t3_r50_final_rft:
    description: "Table 3 row 8: the final R50 model fine-tuned on REAL275 (evaluated after the rft stage)"
    table: table3_components
    row: "R50 | BC center, z | Aug v | CW v | WS v | RFT v"
    stage: rft
    overrides:
      model: {pose_head: {box_conditioning: [center, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t3_swinl_final:
    description: "Table 3 row 9 (shaded, Table 2 YOPO Swin-L): the final configuration with Swin-L"
    table: table3_components
    row: "Swin-L | BC center, z | Aug v | CW v | WS v | RFT x"
    overrides:
      model: {backbone: swinl, pose_head: {box_conditioning: [center, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t3_swinl_final_rft:
    description: "Table 3 row 10 (shaded, Table 2 YOPO Swin-L*, Table 7 REAL275 YOPO): Swin-L fine-tuned on REAL275"
    table: table3_components
    row: "Swin-L | BC center, z | Aug v | CW v | WS v | RFT v"
    stage: rft
    overrides:
      model: {backbone: swinl, pose_head: {box_conditioning: [center, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t4_r50_mc_off_rot5_depth5_scale5:
    description: "Table 4 row 1: 3D matching cost off, loss weights rot/depth/scale = 5.0/5.0/5.0 (BC center, Aug, CW)"
    table: table4_matching
    row: "BC center | MC x | rot 5.0 | depth 5.0 | scale 5.0"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: false}
      loss: {rot: 5.0, depth: 5.0, scale: 5.0}
      data: {loader: {box_source: direct}}
  t4_r50_mc_on_rot5_depth5_scale5:
    description: "Table 4 row 2: 3D matching cost on, loss weights rot/depth/scale = 5.0/5.0/5.0 (BC center, Aug, CW)"
    table: table4_matching
    row: "BC center | MC v | rot 5.0 | depth 5.0 | scale 5.0"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 5.0, scale: 5.0}
      data: {loader: {box_source: direct}}
  t4_r50_mc_off_rot5_depth50_scale50:
    description: "Table 4 row 3: 3D matching cost off, loss weights rot/depth/scale = 5.0/50.0/50.0 (BC center, Aug, CW)"
    table: table4_matching
    row: "BC center | MC x | rot 5.0 | depth 50.0 | scale 50.0"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: false}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t4_r50_mc_on_rot5_depth50_scale5:
    description: "Table 4 row 4: 3D matching cost on, loss weights rot/depth/scale = 5.0/50.0/5.0 (BC center, Aug, CW)"
    table: table4_matching
    row: "BC center | MC v | rot 5.0 | depth 50.0 | scale 5.0"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 5.0}
      data: {loader: {box_source: direct}}
  t4_r50_mc_on_rot5_depth50_scale50:
    description: "Table 4 row 5: 3D matching cost on, loss weights rot/depth/scale = 5.0/50.0/50.0 (BC center, Aug, CW)"
    table: table4_matching
    row: "BC center | MC v | rot 5.0 | depth 50.0 | scale 50.0"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_none:
    description: "Table 5 row 1: box conditioning of no branch (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center x | rot x | size x | z x"
    overrides:
      model: {pose_head: {box_conditioning: [], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_center:
    description: "Table 5 row 2: box conditioning of center (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center v | rot x | size x | z x"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_center_rot:
    description: "Table 5 row 3: box conditioning of center, rot (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center v | rot v | size x | z x"
    overrides:
      model: {pose_head: {box_conditioning: [center, rot], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_center_size:
    description: "Table 5 row 4: box conditioning of center, size (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center v | rot x | size v | z x"
    overrides:
      model: {pose_head: {box_conditioning: [center, size], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_center_z:
    description: "Table 5 row 5: box conditioning of center, z (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center v | rot x | size x | z v"
    overrides:
      model: {pose_head: {box_conditioning: [center, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_center_rot_z:
    description: "Table 5 row 6: box conditioning of center, rot, z (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center v | rot v | size x | z v"
    overrides:
      model: {pose_head: {box_conditioning: [center, rot, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_center_size_z:
    description: "Table 5 row 7: box conditioning of center, size, z (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center v | rot x | size v | z v"
    overrides:
      model: {pose_head: {box_conditioning: [center, size, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t5_r50_bc_all:
    description: "Table 5 row 8: box conditioning of center, rot, size, z (Aug, CW, 3D matching, 5/50/50)"
    table: table5_box_conditioning
    row: "Center/Rotation/Size/Z: center v | rot v | size v | z v"
    overrides:
      model: {pose_head: {box_conditioning: [center, rot, size, z], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t6_r50_direct:
    description: "Table 6: R50, direct 2D box supervision (BC center, Aug, CW, 3D matching, 5/50/50)"
    table: table6_box_supervision
    row: "R50 | BC center | Box v"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t6_r50_projected:
    description: "Table 6: R50, projected 3D cuboid box supervision (BC center, Aug, CW, 3D matching, 5/50/50)"
    table: table6_box_supervision
    row: "R50 | BC center | Box x"
    overrides:
      model: {pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: projected}}
  t6_swinl_direct:
    description: "Table 6: Swin-L, direct 2D box supervision (BC center, Aug, CW, 3D matching, 5/50/50)"
    table: table6_box_supervision
    row: "Swin-L | BC center | Box v"
    overrides:
      model: {backbone: swinl, pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: direct}}
  t6_swinl_projected:
    description: "Table 6: Swin-L, projected 3D cuboid box supervision (BC center, Aug, CW, 3D matching, 5/50/50)"
    table: table6_box_supervision
    row: "Swin-L | BC center | Box x"
    overrides:
      model: {backbone: swinl, pose_head: {box_conditioning: [center], class_wise: true}}
      train: {augment: {enabled: true}}
      matcher: {use_3d_costs: true}
      loss: {rot: 5.0, depth: 50.0, scale: 50.0}
      data: {loader: {box_source: projected}}
  coco_dino:
    description: "Plain COCO DINO-4scale (no pose head, 91 classes, 900 queries): the detector the paper initialises from"
    overrides:
      model: {num_classes: 91, num_queries: 900, pose_head: {enabled: false}}
