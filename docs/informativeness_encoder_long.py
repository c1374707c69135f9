"""The long encoder-classifier run of docs/informativeness.md (48 props, 100 episodes a class, 6 000 steps, 15 Hz)."""
import json, time, numpy as np
from cmtouch.collect.informativeness import GenerationConfig, generate_episodes, informativeness_curve
cfg = GenerationConfig(policy="mpo", policy_kwargs='{"std_scale": 0.1}', env_kwargs='{"position_jitter": 0.002, "height_jitter": 0.001}', dataset="props")
data = generate_episodes(cfg, list(range(48)), 110, workers=1, cache_dir="runs/informativeness/exp/C_s01_j2/cache")
t=time.time()
c = informativeness_curve(data, shots=(100,), n_test=10, classifier="encoder", encoder_steps=6000, time_stride=2)
c["seconds"]=time.time()-t
print(c.to_string()); c.to_csv("runs/informativeness/exp/enc6000_stride2.csv", index=False)
