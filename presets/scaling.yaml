description: >
  Method or budget? (docs/scaling.md: the question and the decision rule, written before the run.)
  The small preset's props data (all 48 props, 30 episodes each, 10 test), then CM-GEN and CMC
  pretrained on props-all for 3 fresh seeds with checkpoints at 0, 100, ..., 3 200 steps, and a
  shuffled-pairs CM-GEN control (4 seeds, the same steps); every checkpoint scored on props within
  (1 / 5 / 20 shots, 5 few-shot seeds) against raw features and the run's own step 0. Budgeted for
  the slower CPU kind (AMD, AVX2, fp32); the YCB arm does not fit beside it (docs/scaling.md).
stages:
  # Three collection processes on 2 cores: an episode's main thread waits on llvmpipe's render
  # thread, so two processes leave ~0.6 of a core idle (measured with top); the bytes do not
  # depend on the worker count (each episode's seed is its own).
  - name: 01_collection-props
    notebook: 01_collection.ipynb
    parameters: {dataset: props, per_class: 30, test_per_class: 10, episode_steps: 200, workers: 3,
                 compare_episodes: 1, informativeness_shots: "1,5,10,20", informativeness_steps: 300}
  # Two one-thread processes side by side, ten runs, five each: on an AVX2-only AMD EPYC (fp32, with
  # the conv-call split) a step side by side takes 0.245 s for CM-GEN and 0.222 s for CMC (the small
  # preset's records, 2026-12-18). 3200 steps of 8 x 50 = 1.28e6 touch steps, 1/750 of the paper's
  # (docs/scaling.md, third amendment).
  - notebook: 07_scaling_pretrain.ipynb
    needs: ["01_collection-props"]
    parameters: {objectives: [gen, cmc], seeds: [100, 101, 102], steps: 3200,
                 keep_steps: [0, 100, 200, 400, 800, 1600, 3200], control_seeds: [100, 101, 102, 103], ycb_seeds: [],
                 batch_size: 8, seq_len: 50, vision_steps: 10, ckpt_every: 400, precision: auto, workers: 2}
  # Every kept checkpoint and raw features on props within, the same subsets and inits for all;
  # the mean over steps (the small preset's validation choice) and its classifier recipe.
  - notebook: 08_scaling.ipynb
    needs: ["07_scaling_pretrain"]
    parameters: {objectives: [gen, cmc], seeds: [100, 101, 102], steps: 3200,
                 keep_steps: [0, 100, 200, 400, 800, 1600, 3200], control_seeds: [100, 101, 102, 103],
                 batch_size: 8, seq_len: 50, vision_steps: 10, shots: [1, 5, 20], fewshot_seeds: 5,
                 pooling: mean, classifier_steps: 300, lr: 0.001, classifier_batch_size: 64, patience: 3,
                 slope_min_step: 100, also_up_to: [1600], workers: 2}
