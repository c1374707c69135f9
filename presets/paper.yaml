description: >
  The paper's scale (SPEC §2-5): ~1700 episodes per props class, ~10000 per YCB object,
  300 000 pretraining steps of 16 × 200, 50 000 few-shot steps, 5 seeds. Needs a GPU for
  pretraining and a cluster for collection (see the README: Ray, torchrun).
stages:
  - notebook: 00_environment.ipynb
    parameters: {render_size: 256, include_ycb: true, episode_steps: 200, film_every: 20}
  - name: 01_collection-props
    notebook: 01_collection.ipynb
    parameters: {dataset: props, per_class: 1700, test_per_class: 200, episode_steps: 200, workers: 16}
  - name: 01_collection-ycb
    notebook: 01_collection.ipynb
    parameters: {dataset: ycb, per_class: 10020, test_per_class: 1020, episode_steps: 200, workers: 16}
  - notebook: 02_pretraining.ipynb
    foreach: {objective: [l3, cmdc, tcn, cmc, cpc, cpc_h, gen]}
    needs: ["01_collection-*"]
    parameters: {steps: 300000, all_seeds: [0, 1], curve_points: 6, batch_size: 16, seq_len: 200,
                 vision_steps: 0, ckpt_every: 5000, precision: fp32, device: cuda}
  # The paper's classifier recipe: 50 000 full-batch steps at Adam 1e-4; within chooses the headline
  # episode feature on validation episodes first, the other experiments reuse it.
  - name: 03_few_shot-within
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*"]
    parameters: &fewshot {experiment: within, shots: [1, 3, 5, 10, 25, 50, 100], seeds: 5, pretrain_seeds: [0, 1],
                          steps: 50000, lr: 0.0001, batch_size: 0, encoder_steps: 50000, encoder_batch_size: 32,
                          probes: true, finetune: true, feature_variants: true, device: cuda}
  - name: 03_few_shot-unseen
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: unseen, pretrain_seeds: [0], feature_variants: false}
  - name: 03_few_shot-cross
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: cross, feature_variants: false}
  - name: 03_few_shot-pose
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: pose, feature_variants: false}
  - notebook: 04_tables.ipynb
    needs: ["03_few_shot-*"]
  - notebook: 05_radar_plots.ipynb
    needs: ["03_few_shot-*"]
  - notebook: 06_compute_curve.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {shots: [1, 5, 25, 100], seeds: 3, pretrain_seeds: [0, 1], steps: 50000, lr: 0.0001, batch_size: 0}
