description: >
  Method or budget? (docs/scaling.md has the decision rule, written before the run.) The small
  preset's data (all 48 props, 10 YCB objects), then CM-GEN and CMC pretrained on props-all for 3
  fresh seeds with checkpoints at 0-3 200 steps, a shuffled-pairs CM-GEN control, and a YCB arm;
  each checkpoint scored on props within (1 / 5 / 20 shots, 5 few-shot seeds) against raw features
  and the run's own step 0. Budgeted for the slower CPU kind (AMD, AVX2, fp32): README has the time.
stages:
  - name: 01_collection-props
    notebook: 01_collection.ipynb
    parameters: {dataset: props, per_class: 30, test_per_class: 10, episode_steps: 200, workers: 2,
                 compare_episodes: 1, informativeness_shots: "1,5,10,20", informativeness_steps: 300}
  - name: 01_collection-ycb
    notebook: 01_collection.ipynb
    parameters: {dataset: ycb, per_class: 180, test_per_class: 60, episode_steps: 100, workers: 2,
                 compare_objects: "0,4,8", compare_episodes: 1, informativeness_shots: "1,5,10",
                 informativeness_steps: 300}
