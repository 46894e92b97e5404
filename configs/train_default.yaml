# Default reasoning checkpoint: XFeat (64-d texture) + EfficientNet-Lite0 (semantic), trained on the CPU.
#   semcond train configs/train_default.yaml            (add --resume to continue an interrupted run)
# Relative paths are relative to this file. Outputs: out/train_default/{checkpoint.pt, checkpoint_best.pt,
# log.jsonl, loss_curve.png, report.json}; the pair cache (frozen-network outputs + ground truth) and the
# generated synthetic scenes go to out/train_cache and are reused by later runs with the same data settings.
#
# Data: synthetic indoor scenes (exact depth + poses, generated on the fly), real Herz-Jesus-P25 pairs (ground-truth
# cameras, LighterGlue candidates kept by the true epipolar geometry) and random homographies of the same photos.
# fountain-P11 is the held-out evaluation scene: it must never appear here.
out_dir: ../out/train_default
extractor: xfeat
extractor_options: {detection_threshold: 0.0}
semantic: efficientnet_lite0
semantic_weights: null           # packaged ImageNet weights
semantic_options: {}

data:
  cache_dir: ../out/train_cache
  top_k: 1024                    # keypoints stored per image
  num_keypoints: 512             # keypoints per image fed to training (best-scored first)
  px_thresh: 3.0
  neg_thresh: 5.0
  depth_tol: 0.2
  val_fraction: 0.12             # of the Herz-Jesus photos (split: auto) held out for validation
  seed: 0
  sources:
    - kind: synthetic            # depth + pose pairs with covisibility in [0.4, 0.8]
      seeds: [101, 102]
      n_map: 36
      n_test: 0
      max_pairs: 90             # per scene
      covisibility: [0.4, 0.8]
      split: train
    - kind: synthetic            # a scene never seen in training, for validation
      seeds: [201]
      n_map: 20
      n_test: 0
      max_pairs: 24
      covisibility: [0.4, 0.8]
      split: val
    - kind: multiview            # real 3-D viewpoint changes: GT cameras + LighterGlue candidates, epipolar check
      dataset: strecha:${SEMCOND_SHARED_DATA:-../../shared/data}/strecha/Herz-Jesus-P25
      max_gap: 4
      long_edge: 640
      epipolar_px: 1.0
      split: auto                # data.val_fraction of the pairs validate
    - kind: homography
      images: ${SEMCOND_SHARED_DATA:-../../shared/data}/strecha/Herz-Jesus-P25/images
      pairs_per_image: 10
      long_edge: 640
      split: auto
      homography: {max_rotation_deg: 25, scale_range: [0.7, 1.4], max_perspective: 0.25,
                   max_translation: 0.15, min_overlap: 0.35}
      photometric: {brightness: 0.15, contrast: 0.25, gamma: [0.75, 1.35], noise_std: 3.0,
                    blur_prob: 0.3, max_blur_sigma: 1.2}

model: {dim: 256, layers: 5, heads: 1, mlp_ratio: 2, dropout: 0.0, init: identity}
loss: {temperature: 0.1, dustbin: 0.5, negative_weight: 1.0}   # dustbin: see semcond_core/training/loss.py

train:
  steps: 1000
  batch_size: 4
  lr: 2.0e-4                     # 2x the paper's 1e-4: the CPU budget allows only a few thousand steps
  grad_clip: 1.0
  seed: 0
  device: auto
  precision: bf16                # ~4x faster attention on this CPU (AMX); loss in fp32
  threads: null
  checkpoint_every: 200
  log_every: 10
  val_every: 200
  val_max_pairs: 48
  select: calibrated_precision   # checkpoint_best.pt: most precise at the calibrated min_score (see train.py)
