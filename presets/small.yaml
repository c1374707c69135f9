description: >
  The laptop-CPU study (2 cores): all 48 props and 10 YCB objects, short pretraining with
  vision subsampling, 3 few-shot seeds. Budget from measured costs (collection ~45 min,
  42 pretraining runs of 150 steps, few-shot on cached features; README has the measured time).
stages:
  - notebook: 00_environment.ipynb
    parameters: {render_size: 160, include_ycb: true, episode_steps: 200, film_every: 20}
  - name: 01_collection-props
    notebook: 01_collection.ipynb
    parameters: {dataset: props, per_class: 30, test_per_class: 10, episode_steps: 200, workers: 2,
                 compare_episodes: 1, informativeness_shots: "1,5,10,20", informativeness_steps: 300}
  - name: 01_collection-ycb
    notebook: 01_collection.ipynb
    # 60 test episodes (one per pose) + 120 train (two per pose) per object.
    parameters: {dataset: ycb, per_class: 180, test_per_class: 60, episode_steps: 100, workers: 2,
                 compare_objects: "0,4,8", compare_episodes: 1, informativeness_shots: "1,5,10",
                 informativeness_steps: 300}
  - notebook: 02_pretraining.ipynb
    foreach: {objective: [l3, cmdc, tcn, cmc, cpc, cpc_h, gen]}
    needs: ["01_collection-*"]
    # One torch thread: on 2 cores anything running beside two threads made them ~20x slower.
    parameters: {steps: 150, batch_size: 8, seq_len: 50, vision_steps: 10, ckpt_every: 50, num_threads: 1}
  # Few-shot: 300 minibatch steps at lr 1e-3 stand in for the paper's 50 000 full steps at 1e-4
  # (CPU budget; docs/deviations.md); scratch trains 100 steps; probes and fine-tuning are left
  # to the paper preset. Pose has two train episodes per pose, so its shots stop at 2.
  - notebook: 03_few_shot.ipynb
    foreach: {experiment: [within, unseen, cross]}
    needs: ["02_pretraining-*"]
    parameters: &fewshot {shots: [1, 5, 20], seeds: 3, steps: 300, lr: 0.001, batch_size: 64, encoder_steps: 100,
                          encoder_batch_size: 16, probes: false, finetune: false, num_threads: 1}
  - name: 03_few_shot-pose
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*"]
    parameters: {<<: *fewshot, experiment: pose, shots: [1, 2]}
  - notebook: 04_tables.ipynb
    needs: ["03_few_shot-*"]
    parameters: {shots: [1, 5, 20], pose_shots: [1, 2], pose_object_shot: 2}
  - notebook: 05_radar_plots.ipynb
    needs: ["03_few_shot-*"]
    parameters: {confusion_shot: 2}
