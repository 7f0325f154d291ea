"""Train ReMASTER on RGB, checkpoint every N episodes and record every 10th training episode
(helper for the analysis report, not repo code)."""
import sys, time
import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
import sb3_remaster  # noqa
from sb3_remaster import ReMASTER
from remaster_lab.analysis.recording import RecordEpisodesCallback

th.set_num_threads(1)
out = sys.argv[1]; episodes = int(sys.argv[2]); every = int(sys.argv[3]); seed = int(sys.argv[4]) if len(sys.argv) > 4 else 0

class Ckpt(BaseCallback):
    def __init__(self):
        super().__init__(); self.last = 0; self.t0 = time.time()
    def _on_step(self):
        m = self.model
        if m._episode_num - self.last >= every:
            self.last = m._episode_num
            sr = float(np.mean(m.ep_success_buffer)) if m.ep_success_buffer else float("nan")
            ln = float(np.mean([e["l"] for e in m.ep_info_buffer])) if m.ep_info_buffer else float("nan")
            m.save(f"{out}_ep{m._episode_num}")
            m.save(f"{out}_latest")
            print(f"ep {m._episode_num} steps {m.num_timesteps} t {time.time()-self.t0:.0f}s success {sr:.2f} len {ln:.1f}", flush=True)
        return True

env = gym.make("SequentialTargets-v0", sequence="RGB")
model = ReMASTER("MtsrnnPolicy", env, seed=seed, verbose=0)
rec = RecordEpisodesCallback(10, f"{out}_training_episodes.npz", mode="training", save_every=100,
                             meta={"agent": f"seed{seed}", "phase": "RGB"})
model.learn(max_episodes=episodes, callback=[Ckpt(), rec])
model.save(f"{out}_final")
print("done", model._episode_num, flush=True)
