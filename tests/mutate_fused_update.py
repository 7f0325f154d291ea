"""
The fused update's tests against one-line breaks of its maths (a factor, a mask, a transpose, the
leak, the generator's scale, ...): each mutation below must make them fail. Not part of the suite
(it takes ~25 minutes); run it by hand after changing ``sb3_remaster/common/fused_update.py``:

    python tests/mutate_fused_update.py [--keep DIR] [--only NAME]

It exports the committed tree (``git archive HEAD``) to a temporary directory, applies each
mutation there in turn and runs ``pytest -x tests/test_fused_update.py tests/test_update_oracle.py
-k "fused or fast or generator or lstm"`` on it (the checkout itself is never touched), and prints
CAUGHT or SURVIVED per mutation; the exit status is 1 if any survived.
"""

# ruff: noqa: E501  (a mutation is the exact text of a line of the module and its replacement)
import argparse
import os
import pathlib
import subprocess
import sys
import tempfile
import time

#: (name, the line's text, its mutation): each text occurs exactly once in the module
MUTATIONS = [
    (
        "value-grad factor",
        "value_grad[l, t, b] = err * m * (-2.0 * value_scale)",
        "value_grad[l, t, b] = err * m * (-1.0 * value_scale)",
    ),
    (
        "value-grad mask",
        "value_grad[l, t, b] = err * m * (-2.0 * value_scale)",
        "value_grad[l, t, b] = err * (-2.0 * value_scale)",
    ),
    ("tanh derivative", "* (1.0 - tm * tm)", "* (1.0 - tm)"),
    ("actor mask", "pre_grad[t, b, a] = err * m * (-2.0", "pre_grad[t, b, a] = err * (-2.0"),
    (
        "action head transpose",
        "_mm_nt(out_1, heads[offset : offset + A * n1].reshape(A, n1), pre, scal, False)",
        "_mm_nt(out_1, np.ascontiguousarray(heads[offset : offset + A * n1].reshape(n1, A).T), pre, scal, False)",
    ),
    (
        "action head transpose in the backward",
        "w = heads[action_offset + a * n1 : action_offset + (a + 1) * n1]",
        "w = heads[action_offset + a : action_offset + A * n1 : A]",
    ),
    (
        "leak",
        "self.dims, self.leaks = backend.layout.dims, backend.leaks",
        "self.dims, self.leaks = backend.layout.dims, backend.leaks * 0.9",
    ),
    ("generator scale", "out[i] = u * _ZIG_X[layer]", "out[i] = 0.99 * u * _ZIG_X[layer]"),
    ("rho clip", "rho = math.exp(min(log_ratio, log_rho_max))", "rho = math.exp(log_ratio)"),
    ("done mask", "gammas[l] * not_done * nb[l]", "gammas[l] * nb[l]"),
    ("next-value step", "else next_values[:, t + 1, b]", "else next_values[:, t, b]"),
    ("advantage level", "if l == 0:\n                    td_1 = td", "if l == L - 1:\n                    td_1 = td"),
    ("rmsprop square", "s = square[i] * coef[0] + coef[1] * g * g", "s = square[i] * coef[0] + coef[1] * g"),
    ("grad clip", "factor = min(max_norm / (norms[k] + 1e-6), 1.0)", "factor = max_norm / (norms[k] + 1e-6)"),
    (
        "action bias grad",
        "head_grads[1, action_offset + A * n1 + a] += g",
        "head_grads[1, action_offset + A * n1 + a] = g",
    ),
    (
        "stored pass B",
        "src_b = next_obs[t, b] if t < T else next_obs[T - 1, b]",
        "src_b = obs[t, b] if t < T else next_obs[T - 1, b]",
    ),
    ("training noise block", "given[(t * 3 * n + 2 * n) * nl", "given[(t * 3 * n + n) * nl"),
    ("next values column", "_heads(out_t, S, n_target_cols, n, S,", "_heads(out_t, S, n_target_cols, 0, S,"),
    ("actor target scale", "/ (2.0 * std * std)", "/ (std * std)"),
    ("single value", "if cfg[_CFG_SINGLE_VALUE] != 0.0 and l > 0:", "if cfg[_CFG_SINGLE_VALUE] != 0.0 and l >= 0:"),
    (
        "actor norm without the core",
        "norms[1] = math.sqrt(core_squares[1] + _sum_squares(head_grads[1, action_offset:]))",
        "norms[1] = math.sqrt(_sum_squares(head_grads[1, action_offset:]))",
    ),
    (
        "value head weight grad",
        "gw[i] += g * c[i]\n                    dst[i] = g * w[i]",
        "gw[i] += g * c[i]\n                    dst[i] = g * c[i]",
    ),
    (
        "lstm bias_hh gradient",
        "_copy(core_grads[k, G * (D + H + 1) :], grad_bias[k])",
        "_copy(core_grads[k, G * (D + H + 1) :], 0.5 * grad_bias[k])",
    ),
    (
        "lstm training gates",
        "_copy(train_gates[g, t].reshape(n * H), gates[g, t, :n].reshape(n * H))",
        "_copy(train_gates[g, t].reshape(n * H), gates[g, t, n:].reshape(n * H))",
    ),
    (
        "lstm pass B stored state",
        "h0[n + b, i] = first_step_states[0][b, i] if from_stored else initial_states[0][b, i]",
        "h0[n + b, i] = initial_states[0][b, i]",
    ),
    (
        "lstm target weights",
        "w_ih, w_hh, bias = _lstm_weights(target_theta, D, H)",
        "w_ih, w_hh, bias = _lstm_weights(theta, D, H)",
    ),
    ("frozen segments stepped", "start, stop = segments[j, 0], segments[j, 1]", "start, stop = 0, segments[j, 1]"),
]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keep", default=None, help="export into this (new) directory and keep it")
    parser.add_argument("--only", default=None, help="run only the mutations whose name contains this")
    args = parser.parse_args()
    mutations = [m for m in MUTATIONS if args.only is None or args.only in m[0]]
    if not mutations:
        raise SystemExit(f"--only {args.only!r}: no mutation's name contains it")
    repo = pathlib.Path(__file__).resolve().parents[1]
    root = pathlib.Path(args.keep or tempfile.mkdtemp(prefix="mutate_fused_"))
    root.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", "HEAD"], cwd=repo, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    module = root / "sb3_remaster/common/fused_update.py"
    original = module.read_text()
    env = {**os.environ, "PYTHONPATH": str(root)}
    for name, old, _ in MUTATIONS:  # all checked before any runs: a stale one stops the script at once
        if original.count(old) != 1:
            raise SystemExit(f"mutation {name!r}: its line occurs {original.count(old)} times, not once")
    survived = []
    for name, old, new in mutations:
        module.write_text(original.replace(old, new))
        start = time.time()
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "tests/test_fused_update.py",
                   "tests/test_update_oracle.py", "-k", "fused or fast or generator or lstm"]  # fmt: skip
        proc = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True)
        caught = proc.returncode != 0
        if not caught:
            survived.append(name)
        print(f"{'CAUGHT' if caught else 'SURVIVED':8s}  {name}  ({time.time() - start:.0f} s)", flush=True)
    module.write_text(original)
    print(f"{len(mutations) - len(survived)}/{len(mutations)} caught" + (f"; survived: {survived}" if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
