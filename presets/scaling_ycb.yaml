description: >
  The scaling study's YCB arm (docs/scaling.md, "The YCB arm": the question and the rule, written
  before the run): the small preset's YCB data (10 objects x 60 poses; 120 train, 60 test episodes
  an object), CM-GEN pretrained on YCB-all for 2 fresh seeds with checkpoints at 0, 100, ..., 1 600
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
  # The props arm's recipe (presets/scaling.yaml) on YCB-all, 2 fresh seeds in two one-thread processes
  # side by side: 1600 steps of 8 x 50, K = 10, checkpoints at 0, 100, ..., 1600; no props run.
  - notebook: 07_scaling_pretrain.ipynb
    needs: ["01_collection-ycb"]
    parameters: {objectives: [], seeds: [], steps: 1600, keep_steps: [0, 100, 200, 400, 800, 1600],
                 control_seeds: [], ycb_seeds: [100, 101], ycb_steps: 1600,
                 batch_size: 8, seq_len: 50, vision_steps: 10, ckpt_every: 400, precision: auto, workers: 2}
