# The config that trained checkpoints/xfeat_efficientnet_lite0_v2_cpu_l2_step200.pt (checkpoint_best.pt of this run, step 200,
# exported to float16 with `semcond export`). A copy of configs/train_v2.yaml; the run was started with steps: 2800 and resumed (--resume) with 1800 once the measured s/step was known.
# Reasoning module v2 (issue #13): trained on the real scenes of ../shared/data, CPU-node size (2 layers x 256).
#   semcond train configs/train_v2.yaml            (add --resume to continue an interrupted run)
# Relative paths are relative to this file; ${SEMCOND_SHARED_DATA} (default ../../shared/data) is the data folder.
#
# HELD OUT (never in training nor validation): strecha/fountain-P11 and scenes/llff-fern — the proof
#   (benchmarks/bench_heldout.py) runs on them.
# VALIDATION (checkpoint selection only, never trained on): scenes/ngp-kangaroo.
# TRAINING: Herz-Jesus-P25, nerf-beer, nerf-bird, bundler-kermit, statue-of-liberty (multi-view pairs: ground-truth
#   cameras + LighterGlue candidates kept by the true epipolar geometry) and random homographies of photos/
#   (bsds500, urban100, sun-hays80) with photometric and strong viewpoint augmentation.
# The cache's features have the product's default input identity: reflect padding (the ConditionedConfig default)
# and the semantic backbone at 0.8 x the image (semcond_core/semantic/resolution.py), both part of the cache key and
# of the checkpoint's identity (a checkpoint makes the backbone use the scale it was trained with).
# Bounded cache: frames subsampled (max_frames) and pairs capped per scene (max_pairs).
out_dir: ../out/train_v2
extractor: xfeat
extractor_options: {detection_threshold: 0.0}
semantic: efficientnet_lite0
semantic_weights: null           # packaged ImageNet weights
semantic_options: {scale: 0.8}   # = resolution.WEIGHT_FREE_SCALE, what the weight-free default uses

data:
  cache_dir: ../out/train_cache
  top_k: 1024                    # keypoints stored per image
  num_keypoints: 512             # keypoints per image fed to training (best-scored first)
  px_thresh: 3.0
  neg_thresh: 5.0
  depth_tol: 0.2
  val_fraction: 0.0
  seed: 0
  sources:
    - kind: multiview
      dataset: strecha:${SEMCOND_SHARED_DATA:-../../shared/data}/strecha/Herz-Jesus-P25
      pairs: gap
      max_gap: 4
      long_edge: 640
      max_pairs: 70
      split: train
    - kind: multiview
      dataset: colmap:${SEMCOND_SHARED_DATA:-../../shared/data}/scenes/nerf-beer
      pairs: nearest
      neighbors: 3
      max_angle_deg: 45
      max_frames: 36
      max_pairs: 70
      long_edge: 640
      split: train
    - kind: multiview
      dataset: colmap:${SEMCOND_SHARED_DATA:-../../shared/data}/scenes/nerf-bird
      pairs: nearest
      neighbors: 3
      max_angle_deg: 45
      max_frames: 40
      max_pairs: 70
      long_edge: 640
      split: train
    - kind: multiview
      dataset: colmap:${SEMCOND_SHARED_DATA:-../../shared/data}/scenes/bundler-kermit
      pairs: gap
      max_gap: 3
      long_edge: 640
      split: train
    - kind: multiview            # internet photos: strong illumination / season changes, unordered
      dataset: colmap:${SEMCOND_SHARED_DATA:-../../shared/data}/scenes/statue-of-liberty
      pairs: nearest
      neighbors: 3
      max_angle_deg: 40
      max_frames: 60
      max_pairs: 90
      long_edge: 640
      split: train
    - kind: homography           # strong viewpoint: ±40°, scale 0.5–2, perspective 0.45
      images: ${SEMCOND_SHARED_DATA:-../../shared/data}/photos
      recursive: true
      max_images: 360
      pairs_per_image: 1
      long_edge: 640
      split: train
      homography: {max_rotation_deg: 40, scale_range: [0.5, 2.0], max_perspective: 0.45,
                   max_translation: 0.2, min_overlap: 0.3}
      photometric: {brightness: 0.2, contrast: 0.35, gamma: [0.6, 1.6], noise_std: 5.0,
                    blur_prob: 0.4, max_blur_sigma: 1.5}
    - kind: multiview            # validation only: a scene never trained on
      dataset: colmap:${SEMCOND_SHARED_DATA:-../../shared/data}/scenes/ngp-kangaroo
      pairs: nearest
      neighbors: 3
      max_angle_deg: 45
      max_pairs: 40
      long_edge: 640
      split: val

model: {dim: 256, layers: 2, heads: 1, mlp_ratio: 2, dropout: 0.0, init: identity}   # CPU-node size (README)
loss: {temperature: 0.1, dustbin: 0.5, negative_weight: 1.0}

train:
  steps: 1800                    # 1.6–2 s/step measured under load 6–10 (1 thread, bf16, 2 layers, 512 kp): ~55 min with validations
  batch_size: 4
  lr: 1.0e-4                     # the paper's
  grad_clip: 1.0
  seed: 0
  device: cpu
  precision: bf16                # ~4x faster attention on this CPU (AMX); loss in fp32
  threads: 1
  checkpoint_every: 200
  log_every: 10
  val_every: 200
  val_max_pairs: 40
  select: precision_and_correct  # never below step 0 (weight-free) in precision or correct matches (selection.py)
