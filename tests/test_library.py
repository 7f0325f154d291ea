"""
The library on its own: ``sb3_remaster`` imports, trains and predicts without the paper's lab
(``remaster_lab``) and without the packages of the extras, and loads none of them.
"""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: A few hundred steps of ReMASTER on the paper's task with a small network, then a prediction;
#: prints the modules of ``LOOKED_FOR`` that the process loaded.
TRAIN = """
import json, sys
{block}
import gymnasium as gym
import numpy as np
import torch as th

import sb3_remaster
from sb3_remaster import ReMASTER

th.set_num_threads(1)
model = ReMASTER(
    "MtsrnnPolicy", "SequentialTargets-v0", seed=0, buffer_size=2000, learning_starts=64, batch_size=4,
    sequence_length=8, policy_kwargs=dict(level_sizes=(8, 4)),
)
model.learn(total_timesteps=400)
assert model.num_timesteps >= 400 and model._n_updates > 0, model._n_updates
env = gym.make("SequentialTargets-v0")
obs, _ = env.reset(seed=1)
action, state = model.predict(obs, state=None, episode_start=np.ones((1,), dtype=bool), deterministic=True)
assert action.shape == (2,), action.shape
looked_for = {looked_for!r}
loaded = [name for name, module in sys.modules.items() if module is not None]  # None: blocked
print(json.dumps(sorted(name for name in loaded if name.split(".")[0] in looked_for)))
"""

#: Makes these top-level packages look not installed: ``import`` raises ModuleNotFoundError and
#: ``importlib.util.find_spec`` gives None (as torch asks before an optional import)
BLOCK = """
for name in {blocked!r}:
    sys.modules[name] = None
"""

#: The lab, and the packages that only its ``paper`` extra (and SB3's ``extra``) bring.
LAB = ("remaster_lab", "matplotlib")
EXTRAS = ("remaster_lab", "matplotlib", "tensorboard", "tqdm", "rich")


def _train(tmp_path: Path, looked_for: tuple[str, ...], blocked: tuple[str, ...] = ()) -> list[str]:
    block = BLOCK.format(blocked=set(blocked)) if blocked else ""
    code = TRAIN.format(block=block, looked_for=set(looked_for))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_training_with_the_library_loads_no_lab_module_and_no_matplotlib(tmp_path):
    assert _train(tmp_path, LAB) == []


def test_the_library_trains_without_the_lab_and_the_extras_installed(tmp_path):
    assert _train(tmp_path, EXTRAS, blocked=EXTRAS) == []


def test_the_library_never_imports_the_lab():
    """No module of ``sb3_remaster`` names ``remaster_lab`` in an import, at any level."""
    offenders = []
    for path in sorted((REPO / "sb3_remaster").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            offenders += [f"{path.relative_to(REPO)}: {name}" for name in names if name.split(".")[0] == "remaster_lab"]
    assert offenders == []
