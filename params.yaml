# YOPO: every knob of the pipeline lives here (validated by workflow/schemas/params.schema.yaml).
# An ablation is an edit of this file, or a named entry of `variants:` below.
# Paper references: "YOPO" = Lee, Seo, Sim, "You Only Pose Once" (shared/seeds LaTeX source).

seed: 42

paths:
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
  synthetic:
    seed: 0
    width: 640
    height: 480
    real: {train: 48, test: 16}      # REAL-like flavour (REAL intrinsics, uint16 depth)
    camera: {train: 48, test: 0}     # CAMERA-like flavour (CAMERA intrinsics, RG-encoded depth)
    min_objects: 1
    max_objects: 6
    max_distractors: 2
  loader:
    box_source: direct        # direct: 2D box from the mask | projected: box of the projected 3D cuboid (Table 6)
    num_workers: 2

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
  dn:
    enabled: true
    number: 100
    label_noise_ratio: 0.5
    box_noise_scale: 1.0
  pose_head:
    enabled: true
    box_conditioning: [center, z]   # BC: any subset of center, z, rot, size (Table 5)
    class_wise: true                # CW: rotation and size outputs per class (Table 3)
    dn_pose_loss: true              # denoising queries also get pose losses (their GT is known)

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

# ----------------------------------------------------------------------------- training
train:
  epochs: 12
  lr: 1.0e-4
  lr_backbone: 1.0e-5
  weight_decay: 1.0e-4
  clip_max_norm: 0.1
  lr_drop_epochs: [11]        # StepLR as DINO: x0.1 after epoch 11 of 12
  lr_gamma: 0.1
  global_batch_size: 16       # = batch_size_per_gpu x GPUs x accumulation steps
  batch_size_per_gpu: 4
  amp: true                   # bf16 autocast on CUDA (ignored on CPU)
  input_size: null            # null: native resolution; [width, height] resizes (K scaled)
  augment:
    enabled: true             # Aug (Table 3): random pixel translations and horizontal flips
    hflip_prob: 0.5
    max_translate_px: 32
  checkpoint_every_steps: 500
  log_every_steps: 20

finetune:                     # RFT: fine-tuning on REAL275 from the joint checkpoint
  epochs: 12
  lr: 1.0e-4
  lr_drop_epochs: [11]

distributed:
  gpus_per_node: 4
  nodes: 1

# ----------------------------------------------------------------------------- evaluation
evaluation:
  protocol: nocs              # nocs (object-deformnet compute_mAP, headline) | strict (LaPose/GIVEPose) | housecat
  top_n: 100                  # predictions kept per image (changes pose mAP under the community protocol)
  score_threshold: 0.0

# ----------------------------------------------------------------------------- named variants
# Each variant is a set of overrides applied on top of the values above
# (`python -m yopo validate --variant NAME`, Snakemake wildcard {variant}).
variants:
  tiny:
    description: CPU-sized YOPO for the embedded synthetic default (same architecture, small widths)
    overrides:
      model: {backbone: resnet_tiny, hidden_dim: 128, nheads: 4, enc_layers: 2, dec_layers: 3, dim_feedforward: 512, num_queries: 50}
      train: {input_size: [320, 240], batch_size_per_gpu: 4, global_batch_size: 4, lr_backbone: 1.0e-4}
