"""
The fused update (``sb3_remaster.common.fused_update``): one compiled call per update that equals
the unfused update (the PyTorch backend's, the reference) with the same neuronal noise given, and
its own noise generator. The oracle tests (``test_update_oracle.py``) run against it too: it is the
default wherever it can run.
"""

import math

import numpy as np
import pytest
import torch as th
from scipy import stats

from sb3_remaster import ReMASTER
from sb3_remaster.common.fused_update import fill_standard_normal


# ----- the generator ------------------------------------------------------------------------------
def test_the_generator_draws_standard_normals():
    draws = np.empty(1_000_000)
    fill_standard_normal(draws, 12345)
    assert abs(draws.mean()) < 5 * 1e-3  # 5 standard errors
    assert abs(draws.var() - 1.0) < 5 * math.sqrt(2.0 / draws.size)
    assert stats.kstest(draws, "norm").pvalue > 1e-3
    # The tail beyond the ziggurat's R (sampled apart) and the wedges' range, at their probabilities
    for edge in (3.442619855899, 2.0, 1.0):
        want = 2.0 * stats.norm.sf(edge) * draws.size
        assert abs((np.abs(draws) > edge).sum() - want) < 5 * math.sqrt(want), edge
    assert abs(stats.skew(draws)) < 0.01 and abs(stats.kurtosis(draws)) < 0.02


def test_the_generator_is_a_function_of_its_seed():
    a, b, c = np.empty(1000), np.empty(1000), np.empty(1000, np.float32)
    fill_standard_normal(a, 7)
    fill_standard_normal(b, 7)
    fill_standard_normal(c, 7)
    assert np.array_equal(a, b)
    np.testing.assert_allclose(c, a, rtol=1e-6)
    fill_standard_normal(b, 8)
    assert not np.allclose(a, b)
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.15


# ----- the update equals the unfused one with the same noise --------------------------------------
def trained_models(dtype, model_kwargs, policy_kwargs):
    """The reference (PyTorch backend, autograd off the heads) and a fused model, same weights."""
    models = []
    for reference in (True, False):
        kwargs = dict(cpu_kernels=False) if reference else {}
        model = ReMASTER(
            "MtsrnnPolicy", "SequentialTargets-v0", learning_starts=10_000, buffer_size=2000, batch_size=4, seed=0,
            policy_kwargs=dict(**kwargs, **policy_kwargs), **model_kwargs,
        )  # fmt: skip
        model.learn(total_timesteps=300)  # collection only: past the default replay's held-back rows
        model.policy.to(dtype)
        if model.target_policy is not None:
            model.target_policy.to(dtype)
        models.append(model)
    reference, fused = models
    with th.no_grad():  # weights away from their initial values (zero biases)
        for p in reference.policy.parameters():
            p.add_(0.05 * th.randn_like(p))
    fused.policy.load_state_dict(reference.policy.state_dict())
    if reference.target_policy is not None:  # a target network apart from the trained one
        with th.no_grad():
            for p in reference.target_policy.parameters():
                p.add_(0.05 * th.randn_like(p))
        fused.target_policy.load_state_dict(reference.target_policy.state_dict())
    assert reference.policy.fused_update() is None and fused.policy.fused_update() is not None
    return reference, fused


def in_dtype(data, dtype):
    fields = ("observations", "actions", "next_observations", "dones", "rewards", "mask", "behaviour_log_probs")
    changes = {name: getattr(data, name).to(dtype) for name in fields}
    changes["initial_states"] = tuple(s.to(dtype) for s in data.initial_states)
    if data.first_step_states is not None:
        changes["first_step_states"] = tuple(s.to(dtype) for s in data.first_step_states)
    return data._replace(**changes)


def packed_noise(per_level, level_sizes, lead, dtype):
    """The kernel's level-major noise from per-level tensors (None: a level without noise)."""
    parts = [np.zeros(math.prod(lead) * size) if n is None else n.numpy().reshape(-1) for n, size in
             zip(per_level, level_sizes)]  # fmt: skip
    return np.concatenate(parts).astype(dtype)


CASES = {
    "paper": (dict(), dict()),
    "three-levels-some-noise": (dict(), dict(level_sizes=(9, 6, 4), timescales=(1.0, 4.0, 16.0),
                                             noise_std=(0.3, 0.0, 0.1))),  # fmt: skip
    "no-noise": (dict(), dict(level_sizes=(20, 10), noise_std=0.0)),
    "target-network": (dict(target_tau=0.3), dict(level_sizes=(20, 10))),
    "single-value-clips": (dict(single_value=True, max_grad_norm=0.05, actor_target_clip=0.5),
                           dict(level_sizes=(20, 10))),  # fmt: skip
    "port-replay": (dict(pass_b_from_stored_state=False,
                         replay_buffer_kwargs=dict(pad_episodes=False, unsampled_newest=0)),
                    dict(level_sizes=(20, 10))),  # fmt: skip
    "lstm": (dict(), dict(rnn_type="lstm")),
    "lstm-target-network-clips-port-replay": (
        dict(target_tau=0.3, max_grad_norm=0.05, pass_b_from_stored_state=False,
             replay_buffer_kwargs=dict(pad_episodes=False, unsampled_newest=0)),
        dict(rnn_type="lstm", level_sizes=(20,))),  # fmt: skip
}


@pytest.mark.parametrize("dtype, rtol", [(th.float64, 1e-9), (th.float32, 2e-4)])
@pytest.mark.parametrize("case", list(CASES))
def test_the_fused_update_equals_the_reference(case, dtype, rtol):
    """Three updates on the same batches and noise: the weights, the optimisers' mean squares, the
    target network and every statistic."""
    model_kwargs, policy_kwargs = CASES[case]
    reference, fused = trained_models(dtype, model_kwargs, policy_kwargs)
    core = reference.policy.core
    flat = th.nn.utils.parameters_to_vector
    for step in range(3):
        np.random.seed(step)
        data = in_dtype(reference.replay_buffer.sample(4), dtype)
        seq_len, n_seq = data.mask.shape
        th.manual_seed(10 + step)
        noise = [None if n is None else n.to(dtype) for n in core.draw_noise(seq_len + 1, 3 * n_seq)]
        core.draw_noise = lambda *args, noise=noise: noise  # the reference's draw, in the model's dtype
        want = reference.gradient_step(data)
        given = packed_noise(noise, core.level_sizes, (seq_len + 1, 3 * n_seq), fused.policy.fused_update().theta.dtype)
        got = fused._fused_gradient_step(fused.policy.fused_update(), data, noise=given)
        th.testing.assert_close(flat(fused.policy.parameters()), flat(reference.policy.parameters()),
                                rtol=rtol, atol=rtol * 1e-2)  # fmt: skip
        for field in want._fields:
            th.testing.assert_close(getattr(got, field), getattr(want, field).to(dtype), rtol=rtol * 10,
                                    atol=rtol * 1e-2, msg=field)  # fmt: skip
        if reference.target_policy is not None:
            th.testing.assert_close(flat(fused.target_policy.parameters()), flat(reference.target_policy.parameters()),
                                    rtol=rtol, atol=rtol * 1e-2)  # fmt: skip
    for k in ("critic_optimizer", "actor_optimizer"):
        for p_ref, p_fused in zip(reference.policy.parameters(), fused.policy.parameters()):
            got_state = getattr(fused.policy, k).state[p_fused]
            want_state = getattr(reference.policy, k).state[p_ref]
            if not p_ref.requires_grad:  # frozen (the LSTM's bias_ih): no state, never changed
                assert not got_state and not want_state and th.equal(p_fused, p_ref)
                continue
            got_square = got_state["square_avg"]
            if not want_state:  # a head this loss has no gradient for: never stepped
                assert th.equal(got_square, th.ones_like(got_square))
                continue
            th.testing.assert_close(got_square, want_state["square_avg"], rtol=rtol, atol=1e-12)


# ----- where it runs ------------------------------------------------------------------------------
def test_the_fused_update_runs_wherever_it_can_and_only_there():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000, seed=0)
    assert model._fused_update() is not None and model.fused_update_in_use
    fused = model._fused_update()
    model.policy.core.input_weight.requires_grad_(False)  # frozen after it was made: made again
    assert model._fused_update() is not fused and model._fused_update().core_segments[0, 0] > 0
    model.policy.core.input_weight.requires_grad_(True)
    model.policy.action_head.bias.requires_grad_(False)
    assert model._fused_update() is None
    model.fused_update = True
    with pytest.raises(ValueError, match="fused_update=True, but .*the heads trained"):
        model._fused_update()
    model.policy.action_head.bias.requires_grad_(True)
    assert model._fused_update() is not None
    hook = model.policy.critic_optimizer.register_step_post_hook(lambda *args: None)  # it would not run
    with pytest.raises(ValueError, match="critic_optimizer's own step: it has step hooks"):
        model._fused_update()
    hook.remove()
    model.policy.critic_optimizer.step = model.policy.critic_optimizer.step  # replaced on the instance
    with pytest.raises(ValueError, match="its step is replaced"):
        model._fused_update()
    del model.policy.critic_optimizer.step
    assert model._fused_update() is not None
    model.policy.actor_optimizer = th.optim.SGD(model.policy.parameters(), lr=1e-3)  # another optimiser
    with pytest.raises(ValueError, match="RMSpropTF"):
        model._fused_update()
    with pytest.raises(ValueError, match="fused_update=True, but .*CPU kernels .*'pytorch'"):
        ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000, fused_update=True,
                 policy_kwargs=dict(rnn_type="lstm", cpu_kernels=False))  # fmt: skip
    lstm = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000, policy_kwargs=dict(rnn_type="lstm"))
    assert lstm._fused_update() is not None  # its bias_ih, frozen by design, is left out
    lstm.policy.value_heads[0].weight.requires_grad_(False)
    with pytest.raises(ValueError, match="the heads trained"):
        lstm.fused_update = True
        lstm._fused_update()
    with pytest.raises(ValueError, match="fused_update must be None, True or False"):
        ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000, fused_update="yes")

    class Hooked(ReMASTER):
        def _on_gradient_step(self, data, targets, stats, replay=None):
            pass

    assert Hooked("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000)._fused_update() is None


def test_a_seeded_run_with_the_fused_update_is_deterministic_and_moves_the_weights():
    weights = []
    for _ in range(2):
        model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_starts=100, buffer_size=2000, seed=3,
                         policy_kwargs=dict(level_sizes=(20, 10)))  # fmt: skip
        before = th.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone()
        model.learn(total_timesteps=400)
        assert model._n_updates > 100
        weights.append(th.nn.utils.parameters_to_vector(model.policy.parameters()).detach())
        assert not th.allclose(weights[-1], before)
    assert th.equal(weights[0], weights[1])


def test_the_fused_update_follows_parameters_given_new_storage_and_stays_out_of_inference_mode():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_starts=100, buffer_size=2000, seed=0,
                     policy_kwargs=dict(level_sizes=(20,), rnn_type="lstm"))  # fmt: skip
    with th.inference_mode():  # made there first: still normal tensors
        assert model.fused_update_in_use and model._fused_update() is not None
    model.learn(total_timesteps=200)
    action_weight = model.policy.action_head.weight.detach().clone()
    for param in (model.policy.action_head.weight, model.policy.core.lstm.weight_hh_l0):
        param.data = param.data.clone()  # by hand: no longer in the flat vectors the kernel writes
        model.train(gradient_steps=1, batch_size=4)
        fused = model._fused_update()  # made again around it: the Parameter is a view of its vectors
        flat = fused.heads if param is model.policy.action_head.weight else fused.theta
        assert flat.ctypes.data <= param.data_ptr() < flat.ctypes.data + flat.nbytes
    assert not th.equal(model.policy.action_head.weight, action_weight)  # and stepped
    # each optimiser's mean squares in a buffer of its own (its state_dict saves only its own)
    squares = [state["square_avg"] for state in model.policy.critic_optimizer.state.values()]
    actor_squares = [state["square_avg"] for state in model.policy.actor_optimizer.state.values()]
    assert {s.untyped_storage().data_ptr() for s in squares}.isdisjoint(
        {s.untyped_storage().data_ptr() for s in actor_squares}
    )


def test_overridden_pieces_keep_the_update_in_parts():
    from sb3_remaster.remaster.policies import ReMASTERPolicy

    class OwnHeads(ReMASTERPolicy):
        def heads(self, level_outputs):
            return super().heads(level_outputs)

    model = ReMASTER(OwnHeads, "SequentialTargets-v0", buffer_size=1000)
    assert not model.fused_update_in_use and model._fused_update() is None
    assert "the policy's heads is overridden" in model._fused_update_unavailable()


@pytest.mark.parametrize("value", [0, 1, "yes"])
def test_fused_update_takes_only_none_or_a_bool(value):
    with pytest.raises(ValueError, match="fused_update must be None, True or False"):
        ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000, fused_update=value)
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000, fused_update=np.bool_(False))
    assert model.fused_update is False and not model.fused_update_in_use


def test_a_change_after_the_fused_update_was_made_is_followed():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_starts=100, buffer_size=2000, seed=0)
    model.learn(total_timesteps=200)
    assert model._fused_update() is not None
    model.policy.fast_backward = False  # the update in parts from now on, and the records say so
    assert not model.fused_update_in_use and model._fused_update() is None
    model.fused_update = True
    with pytest.raises(ValueError, match="fast_backward=True"):
        model._fused_update()
    model.fused_update, model.policy.fast_backward = None, True
    assert model._fused_update() is not None
    extra = th.nn.Parameter(th.zeros(1))
    model.policy.actor_optimizer.add_param_group({"params": [extra]})  # a group the kernel would not step
    assert not model.fused_update_in_use and model._fused_update() is None


@pytest.mark.parametrize("noise_std", [0.0, 0.2])
def test_a_seed_is_drawn_only_where_an_update_has_neuronal_noise(noise_std):
    # Without noise the fused update takes from torch's generator what the unfused one takes
    states = []
    for fused in (None, False):
        model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", learning_starts=300, buffer_size=2000, seed=0,
                         fused_update=fused, policy_kwargs=dict(noise_std=noise_std))  # fmt: skip
        model.learn(total_timesteps=200)  # collection only
        th.manual_seed(1)
        model.train(gradient_steps=1, batch_size=4)
        assert model.fused_update_in_use is (fused is None)
        states.append(th.random.get_rng_state())
    assert th.equal(states[0], states[1]) is (noise_std == 0.0)


def test_a_target_network_in_another_dtype_keeps_the_update_in_parts():
    model = ReMASTER("MtsrnnPolicy", "SequentialTargets-v0", buffer_size=1000, target_tau=0.005)
    assert model._fused_update() is not None
    model.target_policy.double()
    assert not model.fused_update_in_use and model._fused_update() is None
    assert model._fused_update_unavailable() == "it needs the target network in the policy's dtype"
