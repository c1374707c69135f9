description: >
  Minutes-scale end-to-end check (CI): tiny renders, 50-step episodes, a handful of
  objects, 3 pretraining steps, one few-shot seed. Exercises every stage; its numbers
  mean nothing.
stages:
  - notebook: 00_environment.ipynb
    # Two props and the YCB objects in the gallery (every object's scene is compiled by the object sweep test).
    parameters: {render_size: 48, gallery_props: "4,13", include_ycb: true, episode_steps: 30, film_every: 10}
  # One props worker: 32 short episodes, and one core left for the environment notebook beside it.
  - name: 01_collection-props
    notebook: 01_collection.ipynb
    parameters: {dataset: props, classes: "29,4,26,30,42,8,13,25", per_class: 3, test_per_class: 1,
                 episode_steps: 24, workers: 1, compare_objects: "4,13", compare_episodes: 1,
                 informativeness_shots: "1,2", informativeness_steps: 5, sample_episodes: 1}
  - name: 01_collection-ycb
    notebook: 01_collection.ipynb
    # Pose needs train and test episodes in every pose: 60 test + 60 train per object; 8 steps each
    # (one pretraining window), since every step renders a frame.
    parameters: {dataset: ycb, classes: "banana,mug,mustard_bottle,scissors", per_class: 120,
                 test_per_class: 60, episode_steps: 8, workers: 2, compare_objects: "4", compare_episodes: 1,
                 informativeness_shots: "1", informativeness_steps: 5, sample_episodes: 1}
  - notebook: 02_pretraining.ipynb
    foreach: {objective: [l3, cmdc, tcn, cmc, cpc, cpc_h, gen]}
    needs: ["01_collection-*"]
    parameters: {steps: 3, set_steps: 2, all_seeds: [0, 1], set_seeds: [0, 1], curve_points: 3, batch_size: 2,
                 seq_len: 8, vision_steps: 4, ckpt_every: 0, device: cpu, num_threads: 1}
  # within first: it chooses the headline episode feature on validation episodes; the others reuse it.
  # The linear and k-NN probes run in within only: their code is the same in every experiment, and
  # 60-way logistic regressions were half of the pose stage.
  # One torch thread everywhere: tiny tensors gain nothing from two, and two threads beside other
  # busy processes ran 15-27x slower on 2 cores (CI shares its machine). within stays in one process: its
  # units take seconds here, and two spawned workers' imports cost more than they save (measured).
  - name: 03_few_shot-within
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*"]
    parameters: &fewshot {experiment: within, shots: [1, 2], seeds: 1, pretrain_seeds: [0, 1], steps: 20,
                          encoder_steps: 3, probes: true, finetune: false, feature_variants: true, num_threads: 1}
  - name: 03_few_shot-cross
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: cross, feature_variants: false, probes: false}
  - name: 03_few_shot-unseen
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: unseen, feature_variants: false, probes: false}
  - name: 03_few_shot-pose
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: pose, feature_variants: false, probes: false}
  - notebook: 04_tables.ipynb
    needs: ["03_few_shot-*"]
    parameters: {shots: [1, 2], pose_object_shot: 1}
  - notebook: 05_radar_plots.ipynb
    needs: ["03_few_shot-*"]
    parameters: {confusion_shot: 1}
  - notebook: 06_compute_curve.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {shots: [1, 2], seeds: 1, pretrain_seeds: [0, 1], steps: 20, num_threads: 1}
