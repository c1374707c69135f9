description: >
  Pretraining and evaluation on the released DeepMind TFRecords (set CMTOUCH_OFFICIAL_DIR to
  the downloaded directory); no simulation, no collection. CPU-sized like the small preset;
  raise steps on a GPU.
stages:
  - notebook: 01_official_data.ipynb
  - notebook: 02_pretraining.ipynb
    foreach: {objective: [l3, cmdc, tcn, cmc, cpc, cpc_h, gen]}
    needs: ["01_official_data"]
    parameters: {steps: 200, batch_size: 8, seq_len: 50, vision_steps: 10, ckpt_every: 100}
  - name: 03_few_shot-within
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*"]
    parameters: &fewshot {experiment: within, shots: [1, 3, 5, 10, 25, 50, 100], seeds: 3, steps: 1000,
                          lr: 0.0001, batch_size: 0, encoder_steps: 100, encoder_batch_size: 32,
                          feature_variants: true}
  - name: 03_few_shot-unseen
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: unseen, feature_variants: false}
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
