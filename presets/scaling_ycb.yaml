description: >
  The scaling study's YCB arm (docs/scaling.md, "The YCB arm": the question and the rule, written
  before the run): the small preset's YCB data (10 objects x 60 poses; 120 train, 60 test episodes
  an object), CM-GEN pretrained on YCB-all for 4 fresh seeds with checkpoints at 0, 100, ..., 3 200
  steps, every checkpoint scored on YCB identity and pose against raw features and the run's own
  step 0, with the YCB ceiling diagnostics. Its own preset: beside the props arm it does not fit
  150 min on 2 cores of the slower CPU kind.
stages:
  # The small preset's YCB collection, byte for byte (the same parameters and seeds).
  - name: 01_collection-ycb
    notebook: 01_collection.ipynb
    parameters: {dataset: ycb, per_class: 180, test_per_class: 60, episode_steps: 100, workers: 3,
                 compare_objects: "0,4,8", compare_episodes: 1, informativeness_shots: "1,5,10",
                 informativeness_steps: 300}
  # The props arm's recipe (presets/scaling.yaml) on YCB-all, 4 fresh seeds (100-101 first, 102-103 added
  # 2026-12-18, docs/scaling.md), two one-thread processes side by side: 3200 steps of 8 x 50, K = 10,
  # checkpoints at 0, 100, ..., 3200 (1600 first; extended the same day, docs/scaling.md); no props run.
  - notebook: 07_scaling_pretrain.ipynb
    needs: ["01_collection-ycb"]
    parameters: {objectives: [], seeds: [], steps: 3200, keep_steps: [0, 100, 200, 400, 800, 1600, 3200],
                 control_seeds: [], ycb_seeds: [100, 101, 102, 103], ycb_steps: 3200,
                 batch_size: 8, seq_len: 50, vision_steps: 10, ckpt_every: 400, precision: auto, workers: 2}
  # Every kept checkpoint and raw features on YCB identity (1 / 5 / 20 shots an object, 5 few-shot seeds) and
  # pose (1 / 2 shots a pose, 2 few-shot seeds: 60-way fits of 10 objects cost ~2.3 s each here, 5 seeds
  # would take ~25 min), then the ceiling diagnostics (docs/scaling.md, "The YCB arm").
  - notebook: 09_scaling_ycb.ipynb
    needs: ["07_scaling_pretrain"]
    parameters: {seeds: [100, 101, 102, 103], steps: 3200, keep_steps: [0, 100, 200, 400, 800, 1600, 3200],
                 batch_size: 8, seq_len: 50, vision_steps: 10, shots: [1, 5, 20], fewshot_seeds: 5,
                 pose_shots: [1, 2], pose_seeds: 2, pooling: mean, classifier_steps: 300, lr: 0.001,
                 classifier_batch_size: 64, patience: 3, encoder_steps: 300, encoder_batch_size: 16,
                 scratch_seeds: 3, slope_min_step: 100, workers: 2}
