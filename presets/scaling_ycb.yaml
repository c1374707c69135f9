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
