description: >
  The laptop-CPU study (2 cores): all 48 props and 10 YCB objects, short pretraining with
  vision subsampling and bf16 where native, two pretraining seeds for every checkpoint, 3 few-shot
  seeds, a compute curve. Budget from measured costs (README has the measured time).
stages:
  - notebook: 00_environment.ipynb
    parameters: {render_size: 160, include_ycb: true, episode_steps: 200, film_every: 20}
  - name: 01_collection-props
    notebook: 01_collection.ipynb
    parameters: {dataset: props, per_class: 30, test_per_class: 10, episode_steps: 200, workers: 3,
                 compare_episodes: 1, informativeness_shots: "1,5,10,20", informativeness_steps: 300}
  - name: 01_collection-ycb
    notebook: 01_collection.ipynb
    # 60 test episodes (one per pose) + 120 train (two per pose) per object.
    parameters: {dataset: ycb, per_class: 180, test_per_class: 60, episode_steps: 100, workers: 3,
                 compare_objects: "0,4,8", compare_episodes: 1, informativeness_shots: "1,5,10",
                 informativeness_steps: 300}
  # Pretraining: the paper init, bf16 where the CPU runs it natively (AMX / AVX512-BF16; fp32
  # elsewhere), 8 × 50 windows with 10 vision frames. The budget goes where the claims are tested:
  # props-all 600 steps and YCB-all 200 with five kept checkpoints for the compute curve (0 = the
  # untrained encoder), Set1/Set2 runs 100 steps; every run with two pretraining seeds, so that no
  # experiment's verdict rests on one. Two processes of one torch thread each: on 2 cores that
  # halves the time, while two threads beside anything else ran ~20x slower.
  - notebook: 02_pretraining.ipynb
    foreach: {objective: [l3, cmdc, tcn, cmc, cpc, cpc_h, gen]}
    needs: ["01_collection-*"]
    parameters: {steps: 600, dataset_steps: {props: 600, ycb: 200}, set_steps: 100, all_seeds: [0, 1],
                 set_seeds: [0, 1], curve_points: 5, batch_size: 8, seq_len: 50, vision_steps: 10,
                 ckpt_every: 100, precision: auto, num_threads: 1, workers: 2}
  # Few-shot: 300 minibatch-64 steps at lr 1e-3 stand in for the paper's 50 000 full steps at 1e-4
  # (CPU budget; docs/deviations.md). within first: it chooses the headline episode feature on
  # validation episodes (never test) and reports every feature variant; the others reuse the choice.
  # Scratch early-stops on a validation part of its shots (patience 3 checks of 50 steps) under a
  # step cap: 300 in within, 200 in unseen / cross, 100 in pose (1–2 shots per pose leave no
  # validation part). Probes and fine-tuning are left to the paper preset. within runs alone (every other
  # experiment reads its feature choice), so its (dataset, pretraining seed) units run in two processes.
  # Then cross, also in two processes (its six units split evenly), and after it unseen beside pose,
  # then beside the compute curve, one process each: unseen (~30 min on the AVX2 AMD) is the longest
  # stage, and pose + the compute curve (~30 min together) fill the other core beside it. With cross
  # paired beside unseen instead (the 2026-12-18 run) the compute curve started only when unseen ended
  # and ran alone for ~14 min; results are the same either way (workers give byte-identical files).
  - name: 03_few_shot-within
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*"]
    parameters: &fewshot {experiment: within, shots: [1, 5, 20], seeds: 3, pretrain_seeds: [0, 1], steps: 300,
                          lr: 0.001, batch_size: 64, encoder_steps: 300, encoder_batch_size: 16, patience: 3,
                          probes: false, finetune: false, feature_variants: true, num_threads: 1, workers: 2}
  - name: 03_few_shot-cross
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: cross, workers: 2, encoder_steps: 200, feature_variants: false}
  - name: 03_few_shot-unseen
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: unseen, workers: 1, encoder_steps: 200, feature_variants: false}
  # Pose has two train episodes per pose, so its shots stop at 2.
  - name: 03_few_shot-pose
    notebook: 03_few_shot.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {<<: *fewshot, experiment: pose, workers: 1, shots: [1, 2], encoder_steps: 100,
                 feature_variants: false}
  - notebook: 04_tables.ipynb
    needs: ["03_few_shot-*"]
    parameters: {shots: [1, 5, 20], pose_shots: [1, 2], pose_object_shot: 2}
  - notebook: 05_radar_plots.ipynb
    needs: ["03_few_shot-*"]
    parameters: {confusion_shot: 2}
  - notebook: 06_compute_curve.ipynb
    needs: ["02_pretraining-*", "03_few_shot-within"]
    parameters: {shots: [1, 5, 20], seeds: 2, pretrain_seeds: [0, 1], steps: 300, lr: 0.001, batch_size: 64,
                 patience: 3, num_threads: 1}
