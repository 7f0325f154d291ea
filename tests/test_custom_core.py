"""The example core of docs/custom_core.md meets the RecurrentCore interface it documents."""

import re
from pathlib import Path

import torch as th

from sb3_remaster.common.recurrent_cores import RecurrentCore

REPO = Path(__file__).resolve().parents[1]


def example_core_class() -> type:
    """The ``GRUCore`` of the page's first Python block, run as the page shows it."""
    page = (REPO / "docs" / "custom_core.md").read_text()
    block = re.search(r"```python\n(.*?)```", page, flags=re.DOTALL).group(1)
    namespace: dict = {}
    exec(compile(block, "docs/custom_core.md", "exec"), namespace)
    return namespace["GRUCore"]


def test_the_pages_example_core_meets_the_interface():
    core = example_core_class()(input_dim=12, hidden_size=6, timescale=4.0)
    assert isinstance(core, RecurrentCore) and core.n_levels == 1
    assert core.level_sizes == (6,) and core.timescales == (4.0,) and core.state_sizes == (6,)
    state = core.initial_state(3)
    assert [tuple(t.shape) for t in state] == [(3, 6)] and all(float(t.abs().sum()) == 0 for t in state)
    assert set(core.named_state(state)) == set(core.state_names) and core.level_output_state_names() == ("h",)
    assert core.draw_noise(5, 3) == [None]

    x = th.randn(5, 3, 12)
    outputs, final = core(x, state, deterministic=False, noise=core.draw_noise(5, 3))
    assert [tuple(o.shape) for o in outputs] == [(5, 3, 6)] and [tuple(t.shape) for t in final] == [(3, 6)]
    th.testing.assert_close(final[0], outputs[0][-1])  # the level's output is the state's h
    again, _ = core(x, state, deterministic=True)
    th.testing.assert_close(again[0], outputs[0])  # noise free: every pass the same
    # one step from the final state continues the window
    step, _ = core(x[-1:], core(x[:-1], state)[1])
    th.testing.assert_close(step[0][0], outputs[0][-1])
    # autograd trains it
    outputs[0].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in core.parameters())
