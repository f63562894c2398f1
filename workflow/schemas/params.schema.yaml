# JSON Schema (draft 2020-12) of params.yaml. Used by the Snakefile (snakemake.utils.validate)
# and by yopo.config.load_params (one loader, one source of defaults).
$schema: "https://json-schema.org/draft/2020-12/schema"
description: YOPO pipeline parameters
type: object
additionalProperties: false
required: [seed, paths, data, model, matcher, loss, train, finetune, distributed, evaluation, variants]

$defs:
  pos_number: {type: number, exclusiveMinimum: 0}
  nonneg_number: {type: number, minimum: 0}
  pos_int: {type: integer, minimum: 1}
  nonneg_int: {type: integer, minimum: 0}
  epochs_list: {type: array, items: {type: integer, minimum: 0}, uniqueItems: true}
  size_pair:
    oneOf:
      - {type: "null"}
      - {type: array, items: {type: integer, minimum: 16}, minItems: 2, maxItems: 2}
  split_counts:
    type: object
    additionalProperties: false
    properties:
      train: {$ref: "#/$defs/nonneg_int"}
      test: {$ref: "#/$defs/nonneg_int"}
    required: [train, test]

properties:
  seed: {type: integer, minimum: 0, default: 42}

  paths:
    type: object
    additionalProperties: false
    properties:
      data: {type: string, default: data}
      resources: {type: string, default: resources}
      results: {type: string, default: results}

  data:
    type: object
    additionalProperties: false
    properties:
      prepare:
        type: object
        additionalProperties: false
        properties:
          max_box_width: {$ref: "#/$defs/pos_int", default: 600}
          max_box_height: {$ref: "#/$defs/pos_int", default: 440}
          min_depth_pixels: {$ref: "#/$defs/nonneg_int", default: 64}
          mug_convention: {enum: [spd, nocs], default: spd}
          broken_camera_val_mesh: {enum: [dmsr, spd], default: dmsr}
          ransac_iterations: {$ref: "#/$defs/pos_int", default: 128}
          ransac_inlier_fraction: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.1}
          seed: {$ref: "#/$defs/nonneg_int", default: 42}
      synthetic:
        type: object
        additionalProperties: false
        properties:
          seed: {$ref: "#/$defs/nonneg_int", default: 0}
          width: {type: integer, minimum: 64, default: 640}
          height: {type: integer, minimum: 64, default: 480}
          real: {$ref: "#/$defs/split_counts", default: {train: 600, test: 96}}
          camera: {$ref: "#/$defs/split_counts", default: {train: 200, test: 0}}
          min_objects: {$ref: "#/$defs/pos_int", default: 1}
          max_objects: {type: integer, minimum: 1, maximum: 12, default: 6}
          max_distractors: {$ref: "#/$defs/nonneg_int", default: 2}
          frames_per_scene: {$ref: "#/$defs/pos_int", default: 10}
          models_per_class: {$ref: "#/$defs/pos_int", default: 8}
          camera_distance:
            type: array
            items: {type: number, minimum: 0.1, maximum: 20}
            minItems: 2
            maxItems: 2
            default: [0.3, 1.5]
          camera_elevation_deg:
            type: array
            items: {type: number, minimum: 5, maximum: 89}
            minItems: 2
            maxItems: 2
            default: [20, 70]
          azimuth_sweep_deg: {type: number, minimum: 0, maximum: 180, default: 35}
          handle_hidden_prob: {type: number, minimum: 0, maximum: 1, default: 0.3}
          handle_visible_min_fraction: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.1}
          depth_noise_mm: {$ref: "#/$defs/nonneg_number", default: 0.0}
          color_noise_max: {$ref: "#/$defs/nonneg_number", default: 3.0}
          png_compression: {type: integer, minimum: 0, maximum: 9, default: 1}
      loader:
        type: object
        additionalProperties: false
        properties:
          box_source: {enum: [direct, projected], default: direct}
          num_workers: {$ref: "#/$defs/nonneg_int", default: 2}
          cache_gb: {$ref: "#/$defs/nonneg_number", default: 0}

  model:
    type: object
    additionalProperties: false
    properties:
      backbone: {enum: [r50, swinl, resnet_tiny], default: r50}
      num_classes:
        oneOf: [{type: "null"}, {$ref: "#/$defs/pos_int"}]
        default: null
      num_feature_levels: {enum: [4, 5], default: 4}
      hidden_dim: {$ref: "#/$defs/pos_int", default: 256}
      nheads: {$ref: "#/$defs/pos_int", default: 8}
      enc_layers: {$ref: "#/$defs/pos_int", default: 6}
      dec_layers: {$ref: "#/$defs/pos_int", default: 6}
      dim_feedforward: {$ref: "#/$defs/pos_int", default: 2048}
      dropout: {type: number, minimum: 0, maximum: 1, default: 0.0}
      enc_n_points: {$ref: "#/$defs/pos_int", default: 4}
      dec_n_points: {$ref: "#/$defs/pos_int", default: 4}
      num_queries: {$ref: "#/$defs/pos_int", default: 100}
      pe_temperature: {$ref: "#/$defs/pos_number", default: 20}
      pe_offset: {type: number, default: 0.0}
      attn_impl: {enum: [gather, grid_sample], default: gather}
      return_interm_indices:
        description: "backbone stages feeding the transformer (0 = stride 4 ... 3 = stride 32); the other levels are stride-2 convolutions on top; null: DINO's (4-scale [1, 2, 3], 5-scale [0, 1, 2, 3])"
        oneOf:
          - {type: "null"}
          - {type: array, items: {type: integer, minimum: 0, maximum: 3}, minItems: 1, maxItems: 4, uniqueItems: true}
        default: null
      resnet_tiny:
        description: "the from-scratch BasicBlock ResNet of backbone resnet_tiny (ignored by r50 / swinl)"
        type: object
        additionalProperties: false
        default: {}
        properties:
          layers:
            description: "BasicBlocks per stage (stride 4, 8, 16, 32)"
            type: array
            items: {$ref: "#/$defs/pos_int"}
            minItems: 4
            maxItems: 4
            default: [1, 1, 1, 1]
          widths:
            description: "channels per stage; multiples of 8 (GroupNorm with 8 groups)"
            type: array
            items: {type: integer, minimum: 8, multipleOf: 8}
            minItems: 4
            maxItems: 4
            default: [16, 32, 64, 128]
          stem_width: {type: integer, minimum: 8, multipleOf: 8, default: 16}
      init:
        type: object
        additionalProperties: false
        default: {}
        properties:
          source:
            enum: [auto, scratch, idea_r50_4scale, idea_r50_5scale, idea_swinl_4scale, idea_swinl_5scale,
                   detrex_r50_4scale, detrex_r50_5scale, detrex_swinl_4scale, detrex_swinl_5scale]
            default: auto
      dn:
        type: object
        additionalProperties: false
        properties:
          enabled: {type: boolean, default: true}
          number: {$ref: "#/$defs/nonneg_int", default: 100}
          label_noise_ratio: {type: number, minimum: 0, maximum: 1, default: 0.5}
          box_noise_scale: {$ref: "#/$defs/nonneg_number", default: 1.0}
      pose_head:
        type: object
        additionalProperties: false
        properties:
          enabled: {type: boolean, default: true}
          box_conditioning:
            type: array
            items: {enum: [center, z, rot, size]}
            uniqueItems: true
            default: [center, z]
          class_wise: {type: boolean, default: true}
          dn_pose_loss: {type: boolean, default: true}
          detach_box: {type: boolean, default: true}
          depth_prior: {$ref: "#/$defs/pos_number", default: 1.0}
          size_prior:
            type: array
            items: {$ref: "#/$defs/pos_number"}
            minItems: 3
            maxItems: 3
            default: [0.15, 0.15, 0.15]

  matcher:
    type: object
    additionalProperties: false
    properties:
      cost_class: {$ref: "#/$defs/nonneg_number", default: 2.0}
      cost_bbox: {$ref: "#/$defs/nonneg_number", default: 5.0}
      cost_giou: {$ref: "#/$defs/nonneg_number", default: 2.0}
      cost_trans: {$ref: "#/$defs/nonneg_number", default: 5.0}
      cost_rot: {$ref: "#/$defs/nonneg_number", default: 2.0}
      use_3d_costs: {type: boolean, default: true}
      focal_alpha: {type: number, minimum: 0, maximum: 1, default: 0.25}

  loss:
    type: object
    additionalProperties: false
    properties:
      cls: {$ref: "#/$defs/nonneg_number", default: 1.0}
      bbox: {$ref: "#/$defs/nonneg_number", default: 5.0}
      giou: {$ref: "#/$defs/nonneg_number", default: 2.0}
      center2d: {$ref: "#/$defs/nonneg_number", default: 5.0}
      depth: {$ref: "#/$defs/nonneg_number", default: 50.0}
      rot: {$ref: "#/$defs/nonneg_number", default: 5.0}
      scale: {$ref: "#/$defs/nonneg_number", default: 5.0}
      focal_alpha: {type: number, minimum: 0, maximum: 1, default: 0.25}
      focal_gamma: {$ref: "#/$defs/nonneg_number", default: 2.0}
      interm_coef: {$ref: "#/$defs/nonneg_number", default: 1.0}

  train:
    type: object
    additionalProperties: false
    properties:
      epochs: {$ref: "#/$defs/pos_int", default: 12}
      lr: {$ref: "#/$defs/pos_number", default: 1.0e-4}
      lr_backbone: {$ref: "#/$defs/nonneg_number", default: 1.0e-5}
      weight_decay: {$ref: "#/$defs/nonneg_number", default: 1.0e-4}
      clip_max_norm: {$ref: "#/$defs/nonneg_number", default: 0.1}
      adam_betas:
        type: array
        items: {type: number, minimum: 0, exclusiveMaximum: 1}
        minItems: 2
        maxItems: 2
        default: [0.9, 0.999]
      optimizer_impl: {type: string, enum: [auto, fused, foreach, for_loop], default: auto}
      lr_drop_epochs: {$ref: "#/$defs/epochs_list", default: [11]}
      lr_gamma: {$ref: "#/$defs/pos_number", default: 0.1}
      global_batch_size: {$ref: "#/$defs/pos_int", default: 16}
      batch_size_per_gpu: {$ref: "#/$defs/pos_int", default: 4}
      amp: {type: boolean, default: true}
      input_size: {$ref: "#/$defs/size_pair", default: null}
      augment:
        type: object
        additionalProperties: false
        properties:
          enabled: {type: boolean, default: true}
          hflip_prob: {type: number, minimum: 0, maximum: 1, default: 0.5}
          max_translate_px: {$ref: "#/$defs/nonneg_int", default: 32}
          multiscale:
            oneOf:
              - {type: "null"}
              - {type: array, items: {type: integer, minimum: 16}, minItems: 1}
            default: null
          max_size: {type: integer, minimum: 16, default: 1333}
          exact_cut_boxes: {type: boolean, default: true}
      amp_dtype: {enum: [bfloat16, float16], default: bfloat16}
      amp_cpu: {enum: [false, true, auto], default: false}
      lr_schedule: {enum: [step, cosine, wsd], default: step}
      min_lr_ratio: {type: number, minimum: 0, maximum: 1, default: 0.0}
      warmup_steps: {$ref: "#/$defs/nonneg_int", default: 0}
      ema:
        type: object
        additionalProperties: false
        properties:
          enabled: {type: boolean, default: false}
          decay: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1, default: 0.9997}
          load_at_drop: {type: boolean, default: false}
      checkpoint_every_steps: {$ref: "#/$defs/pos_int", default: 500}
      keep_checkpoint_steps: {type: array, items: {$ref: "#/$defs/pos_int"}, default: []}
      log_every_steps: {$ref: "#/$defs/pos_int", default: 20}
      eval_every_epochs: {$ref: "#/$defs/nonneg_int", default: 1}
      eval_every_steps: {$ref: "#/$defs/nonneg_int", default: 0}
      eval_max_images:
        oneOf: [{type: "null"}, {$ref: "#/$defs/pos_int"}]
        default: null
      max_minutes:
        oneOf: [{type: "null"}, {$ref: "#/$defs/pos_number"}]
        default: null
      budget_schedule: {type: boolean, default: false}
      pose_loss_warmup_steps: {$ref: "#/$defs/nonneg_int", default: 0}
      pose_loss_warmup_start: {$ref: "#/$defs/nonneg_int", default: 0}
      pose_loss_scale_before_drop: {type: number, minimum: 0, default: 1.0}
      dvclive: {type: boolean, default: false}

  finetune:
    type: object
    additionalProperties: false
    properties:
      epochs: {$ref: "#/$defs/nonneg_int", default: 12}
      lr: {$ref: "#/$defs/pos_number", default: 1.0e-4}
      lr_backbone: {$ref: "#/$defs/nonneg_number", default: 1.0e-5}
      lr_drop_epochs: {$ref: "#/$defs/epochs_list", default: [11]}
      warmup_steps: {$ref: "#/$defs/nonneg_int", default: 0}

  distributed:
    type: object
    additionalProperties: false
    properties:
      gpus_per_node: {$ref: "#/$defs/pos_int", default: 4}
      nodes: {$ref: "#/$defs/pos_int", default: 1}
      find_unused_parameters: {type: boolean, default: false}

  evaluation:
    type: object
    additionalProperties: false
    properties:
      protocol: {enum: [nocs, strict, housecat], default: nocs}
      top_n: {$ref: "#/$defs/pos_int", default: 100}
      score_threshold: {type: number, minimum: 0, maximum: 1, default: 0.0}
      selection: {enum: [pairs, argmax], default: pairs}
      nms_iou:
        oneOf:
          - {type: "null"}
          - {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
        default: null
      nms_class_wise: {type: boolean, default: false}
      convention: {enum: [auto, srt, metric], default: auto}
      viz_examples: {$ref: "#/$defs/nonneg_int", default: 4}
      viz_score_threshold: {type: number, minimum: 0, maximum: 1, default: 0.3}
      bootstrap:
        type: object
        additionalProperties: false
        properties:
          resamples: {$ref: "#/$defs/nonneg_int", default: 1000}
          level: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1, default: 0.9}
          seed: {$ref: "#/$defs/nonneg_int", default: 0}

  workflow:
    # Which index folders each training run uses and how each test set is evaluated
    # (workflow/rules/common.smk). Index folders are results/index/<name>/ (workflow/rules/data.smk).
    type: object
    additionalProperties: false
    properties:
      suites:
        type: object
        propertyNames: {pattern: "^[a-z0-9]+$"}
        additionalProperties:
          type: object
          additionalProperties: false
          required: [joint, val]
          properties:
            joint: {type: array, items: {type: string}, minItems: 1}
            finetune: {type: array, items: {type: string}, default: []}
            val: {type: string}
            variant: {type: ["string", "null"], default: null}
            categories: {enum: [nocs, housecat], default: nocs}
      test_sets:
        type: object
        propertyNames: {enum: [camera25, real275, housecat6d, synthetic]}
        additionalProperties:
          type: object
          additionalProperties: false
          required: [index, suite, protocol, final]
          properties:
            index: {type: string}
            suite: {type: string}
            protocol: {enum: [nocs, strict, housecat]}
            final: {enum: [joint, rft]}
      backbones:
        type: object
        propertyNames: {enum: [r50, swinl, tiny]}
        additionalProperties:
          type: object
          additionalProperties: false
          required: [variant, gpu]
          properties:
            variant: {type: ["string", "null"]}
            gpu: {type: boolean}
            cpu_processes: {$ref: "#/$defs/pos_int", default: 1}
            mem_mb: {$ref: "#/$defs/pos_int", default: 16000}
            runtime_min: {$ref: "#/$defs/pos_int", default: 60}
      ablation_test_set: {enum: [camera25, real275, housecat6d, synthetic], default: real275}
      viz_images: {$ref: "#/$defs/nonneg_int", default: 4}
      bench:
        type: object
        additionalProperties: false
        properties:
          images: {$ref: "#/$defs/pos_int", default: 100}
          warmup: {$ref: "#/$defs/nonneg_int", default: 10}
          input_size: {type: array, items: {type: integer, minimum: 16}, minItems: 2, maxItems: 2, default: [640, 480]}
          batch_size: {$ref: "#/$defs/pos_int", default: 1}

  variants:
    type: object
    # "base" means "no variant" (yopo.config.apply_variant): a variant of that name would be ignored
    propertyNames: {pattern: "^[a-z0-9][a-z0-9_]*$", not: {const: base}}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [overrides]
      properties:
        description: {type: string}
        table: {type: string}
        row: {type: string}
        stage: {enum: [joint, rft], default: joint}
        test_set: {type: string}
        same_as: {type: string}
        overrides: {type: object}
