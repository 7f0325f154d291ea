"""
The yardstick for ReMASTER's update speed: the same update written the plain way, with one
``nn.Linear`` per connection, a Python loop over steps, and autograd for everything (two backward
passes, one per loss). Same maths as ``ReMASTER.gradient_step`` (targets from two no-grad passes,
critic and actor losses, two RMSProp optimisers over all parameters); only the speed differs.
"""

import math

import torch as th
from torch import nn

from sb3_remaster.common.optim import RMSpropTF


class PlainMTSRNN(nn.Module):
    """Two-level MTSRNN with value heads and a policy head, written out step by step."""

    def __init__(self, obs_dim: int = 12, sizes: tuple[int, int] = (100, 50), taus=(2.0, 8.0), action_dim: int = 2):
        super().__init__()
        low, high = sizes
        self.sizes, self.taus = sizes, taus
        self.input_to_low = nn.Linear(obs_dim, low)
        self.low_to_low = nn.Linear(low, low, bias=False)
        self.high_to_low = nn.Linear(high, low, bias=False)
        self.low_to_high = nn.Linear(low, high)
        self.high_to_high = nn.Linear(high, high, bias=False)
        self.value_low = nn.Linear(low, 1)
        self.value_high = nn.Linear(high, 1)
        self.action = nn.Linear(low, action_dim)

    def forward(self, x: th.Tensor, noise_std: float = 0.2) -> tuple[th.Tensor, th.Tensor]:
        seq_len, batch = x.shape[:2]
        c1, u1 = th.zeros(batch, self.sizes[0]), th.zeros(batch, self.sizes[0])
        c2, u2 = th.zeros(batch, self.sizes[1]), th.zeros(batch, self.sizes[1])
        values, means = [], []
        for t in range(seq_len):
            drive1 = self.input_to_low(x[t]) + self.low_to_low(c1) + self.high_to_low(c2)
            u1 = (1 - 1 / self.taus[0]) * u1 + drive1 / self.taus[0]
            c1 = th.tanh(u1 + noise_std * th.randn_like(u1))
            drive2 = self.low_to_high(c1) + self.high_to_high(c2)
            u2 = (1 - 1 / self.taus[1]) * u2 + drive2 / self.taus[1]
            c2 = th.tanh(u2 + noise_std * th.randn_like(u2))
            values.append(th.cat([self.value_low(c1), self.value_high(c2)], dim=1).t())
            means.append(th.tanh(self.action(c1)))
        return th.stack(values, dim=1), th.stack(means)  # (2, seq_len, batch), (seq_len, batch, 2)


def plain_update(net: PlainMTSRNN, optimizers, obs, next_obs, actions, rewards, dones, mask, log_probs, sigma=0.85):
    """One ReMASTER update, the plain way. Tensors are time-major (seq_len, batch, ...)."""
    gammas = th.tensor([0.92, 0.98]).view(2, 1, 1)
    with th.no_grad():
        values, means = net(obs)
        next_values = net(th.cat([obs[:1], next_obs]))[0][:, 1:]
        log_ratio = (-0.5 * ((actions - means) / sigma) ** 2).sum(-1) - 2 * math.log(sigma) - log_probs
        rho = th.exp(th.clamp(log_ratio, max=math.log(16)))
        td = rewards + gammas * (1 - dones) * next_values - values
        value_targets = values + rho * td
        mean_targets = means + (rho * td[0]).unsqueeze(-1) * (actions - means) / (2 * sigma**2)
    values, means = net(obs)
    critic_loss = 1.5 * ((value_targets - values) ** 2 * mask).mean()
    actor_loss = 0.5 * ((mean_targets - means) ** 2 * mask.unsqueeze(-1)).mean() / 2
    params = list(net.parameters())
    critic_grads = th.autograd.grad(critic_loss, params, retain_graph=True, allow_unused=True)
    actor_grads = th.autograd.grad(actor_loss, params, allow_unused=True)
    for optimizer, grads in zip(optimizers, (critic_grads, actor_grads)):
        for param, grad in zip(params, grads):
            param.grad = grad
        optimizer.step()


def make_plain(sizes=(100, 50)):
    net = PlainMTSRNN(sizes=sizes)
    optimizers = (RMSpropTF(net.parameters(), lr=3e-4), RMSpropTF(net.parameters(), lr=1e-4))
    return net, optimizers
