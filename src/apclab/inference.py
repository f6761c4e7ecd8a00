"""Inference of the abstract state s2 by gradient steps on prediction errors (eq. 1-2), model frozen.

For each episode, s2 starts at 0. After each observed transition (s_t, a_t, s_{t+1}), `steps_per_transition`
Adam steps at rate eta descend

    L_t(s2) = ||s_hat_{t+1} - s_{t+1}||^2 + lam ||s2||^2                               (eq. 1)

(`window = "seen"` averages the first term over all transitions observed so far). The batched loss is the sum
of the episodes' losses and Adam is elementwise, so every episode's s2 follows exactly the path it would
follow alone: batching changes speed, not results (tests/test_inference.py).

`S2Inference` is the mechanism: batched inference loops it over time, and the online API for N agents is the
same object with a batch of N. `OneAgentS2Inference` is its one-episode case compiled with numba, for one
online agent of the basis variant, where torch's per-op overhead is most of the time.
"""

from __future__ import annotations

import numpy as np
import torch

from apclab import kernels
from apclab.config import InferenceConfig
from apclab.errors import ApclabError
from apclab.kernels import linear
from apclab.models.apc import APC
from apclab.models.transition import BasisTransition


class S2Inference:
    """Running inference of s2 for a batch of episodes, one transition at a time.

    With `cfg.gradient = "analytic"` (basis variant) each step's gradient is eq. 1 differentiated by hand,
    `Hypernet.input_grad(BasisTransition.error_grad(...))`, with no autograd graph; the first step of a batch of
    2 or more, where every episode's s2 is the prior 0, maps the error gradients through H's Jacobian at 0,
    computed once for all of them. Otherwise
    autograd differentiates `_errors`. Both give the same s2 to rounding (tests/test_fast_paths.py).
    """

    def __init__(self, model: APC, cfg: InferenceConfig, batch: int = 1, device: str | torch.device = "cpu"):
        self.model, self.cfg = model, cfg
        d = model.cfg.d
        dtype = next(model.parameters()).dtype
        self.s2 = torch.zeros(batch, d, device=device, dtype=dtype)
        self._m = torch.zeros_like(self.s2)  # Adam first moment
        self._v = torch.zeros_like(self.s2)  # Adam second moment
        self._k = 0  # Adam step count
        self._step = torch.zeros((), device=device, dtype=dtype)  # the same, for torch._fused_adam_
        self._row_k: torch.Tensor | None = None  # (B, 1) per-episode step counts, once `restart` has been used
        self._h: torch.Tensor | None = None  # RNN state h_{t-1} (rnn variant, window "current")
        self._u: list[torch.Tensor] = []  # s2-independent inputs of the transitions seen (window "seen")
        self._targets: list[torch.Tensor] = []
        self.analytic = cfg.gradient == "analytic" and not model.recurrent
        # one-hot s_t as the rows of M they pick, read in place (BasisTransition.error_grad_rows)
        self._rows = self.analytic and self.s2.device.type == "cpu" and dtype in (torch.float32, torch.float64)

    def restart(self, rows: torch.Tensor) -> None:
        """New episodes in `rows` (indices or a (B,) bool mask): their s2 back to the prior 0 and their Adam state
        to none, the other episodes going on; each row then follows exactly the path it would follow alone (to
        rounding: its own step count in Adam's bias corrections). Window `current` only: with `seen` the
        episodes' histories would differ in length."""
        if self.cfg.window != "current" or self.cfg.final_steps:
            raise ApclabError("S2Inference.restart: needs inference.window = 'current' and no final_steps; the "
                              "episodes of one batch would otherwise have histories of different lengths")
        if self._row_k is None:
            self._row_k = torch.full((len(self.s2), 1), float(self._k), dtype=self.s2.dtype, device=self.s2.device)
        self.s2 = self.s2.clone()
        for t in (self.s2, self._m, self._v, self._row_k):
            t[rows] = 0
        if self._h is not None:
            self._h = self._h.clone()
            self._h[rows] = 0  # the RNN's initial state (transition.py)

    def _adam(self, g: torch.Tensor) -> None:
        """torch.optim.Adam's update, written out so that it runs on a (B, d) batch of independent s2."""
        c = self.cfg
        self._k += 1
        s2 = self.s2.clone()  # a new tensor: the s2 returned before stays as it was
        if c.fused_adam and self._row_k is None:
            self._step += 1
            torch._fused_adam_([s2], [g], [self._m], [self._v], [], [self._step], lr=c.eta, beta1=c.adam_beta1,
                               beta2=c.adam_beta2, weight_decay=0.0, eps=c.adam_eps, amsgrad=False, maximize=False)
            self.s2 = s2
            return
        self._m.mul_(c.adam_beta1).add_(g, alpha=1 - c.adam_beta1)
        self._v.mul_(c.adam_beta2).addcmul_(g, g, value=1 - c.adam_beta2)
        if self._row_k is not None:  # episodes restarted at different times: each row's own step count
            self._row_k += 1
            k = self._row_k
        else:
            k = self._k
        bias1 = 1 - c.adam_beta1**k
        bias2 = 1 - c.adam_beta2**k
        denom = (self._v.sqrt() / (bias2**0.5)).add_(c.adam_eps)
        if self._row_k is not None:
            self.s2 = s2.addcdiv_(self._m, denom * (bias1 / c.eta), value=-1.0)
        else:
            self.s2 = s2.addcdiv_(self._m, denom, value=-c.eta / bias1)

    def _errors(self, top: torch.Tensor, u: torch.Tensor, target: torch.Tensor, seen: bool) -> torch.Tensor:
        """Prediction error per episode (B,) under the current s2: eq. 1's first term. u, target are the newest
        transition's (B, ...), or with `seen` all the transitions' so far (B, t, ...)."""
        if not seen:
            pred, _ = self.model.step(top, u, self._h)
            return ((pred - target) ** 2).sum(-1)
        pred, _ = self.model.predict_from_inputs(top, u)
        return ((pred - target) ** 2).sum(-1).mean(-1)

    def _gradient(self, u: torch.Tensor, target: torch.Tensor, seen: bool) -> torch.Tensor:
        """d/ds2 of the summed errors + lam ||s2||^2 (eq. 1) at the current s2: (B, d)."""
        if not self.analytic:
            s2 = self.s2.detach().requires_grad_(True)
            with torch.enable_grad():
                loss = (self._errors(self.model.top_down(s2), u, target, seen) + self.cfg.lam * (s2**2).sum(-1)).sum()
                (g,) = torch.autograd.grad(loss, s2)
            return g
        hyper, transition = self.model.hypernet, self.model.transition
        with torch.no_grad():
            if self._k == 0 and len(self.s2) > 1:  # every s2 is the prior 0: one H(0) for all (batches of 2+)
                w0, hidden = hyper.forward_saving(self.s2[:1])
                eye = torch.eye(transition.n_basis, dtype=self.s2.dtype, device=self.s2.device)
                jacobian = hyper.input_grad([h.expand(len(eye), -1) for h in hidden], eye)  # (K, d): dw/ds2 at 0
                g_w = self._error_grad(w0.expand(len(self.s2), -1), u, target)
                return linear(g_w, jacobian.t(), matmul=hyper.matmul, min_rows=1)  # g_w @ jacobian
            w, hidden = hyper.forward_saving(self.s2)
            g = hyper.input_grad(hidden, self._error_grad(w, u, target))
            return g.add_(self.s2, alpha=2 * self.cfg.lam)

    def _error_grad(self, w: torch.Tensor, u: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """`BasisTransition.error_grad`, or `error_grad_rows` where u holds the rows of M (int64) that one-hot
        s_t pick."""
        if u.dtype == torch.int64:
            return self.model.transition.error_grad_rows(w, u, target)
        return self.model.transition.error_grad(w, u, target)

    def _descend(self, u: torch.Tensor, target: torch.Tensor, seen: bool) -> None:
        """One Adam step on s2 down the errors of `u`, `target` + lam ||s2||^2 (eq. 1-2)."""
        self._adam(self._gradient(u, target, seen))

    def settle(self, steps: int) -> torch.Tensor:
        """`steps` more Adam steps on the errors of every transition seen, after the episode's last one:
        inference run on towards convergence (`inference.final_steps`)."""
        u, targets = torch.stack(self._u, dim=1), torch.stack(self._targets, dim=1)
        for _ in range(steps):
            self._descend(u, targets, True)
        return self.s2

    def observe_batch(self, s_t: torch.Tensor, a_t: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """One transition per episode: s_t (B, n), a_t (B,), s_next (B, n) -> updated s2 (B, d)."""
        transition = self.model.transition
        with torch.no_grad():
            rows = transition.one_hot_rows(s_t, a_t) if self._rows else None
            # where s_t is one-hot, the rows of M it picks stand for its inputs (read in place)
            u_t = self.model.lower_inputs(s_t[:, None], a_t[:, None])[:, 0] if rows is None else rows
            if self.cfg.window == "seen" or self.cfg.final_steps:  # kept for later steps, all of one kind
                if self._u and (self._u[0].dtype == torch.int64) != (u_t.dtype == torch.int64):
                    self._u = [transition.inputs_of_rows(x) if x.dtype == torch.int64 else x for x in self._u]
                    u_t = transition.inputs_of_rows(u_t) if u_t.dtype == torch.int64 else u_t
                self._u.append(u_t)
                self._targets.append(s_next)
        seen = self.cfg.window == "seen"
        u, target = (torch.stack(self._u, dim=1), torch.stack(self._targets, dim=1)) if seen else (u_t, s_next)
        for _ in range(self.cfg.steps_per_transition):
            self._descend(u, target, seen)
        if self.model.recurrent and self.cfg.window == "current":
            with torch.no_grad():  # carry h_t forward under the s2 just inferred
                _, self._h = self.model.step(self.model.top_down(self.s2), u_t, self._h)
        return self.s2


_VERSION = torch.Tensor._version.__get__  # a tensor's in-place version count
GEMM_AGENTS = 4
"""From this many agents on, `AgentsS2Inference` runs each hypernet layer as one product of all agents' rows
rather than agent after agent (faster from about there on, docs/performance.md)."""
ONEDNN_AGENTS = 48
"""From this many agents per torch thread on, where oneDNN's products beat MKL's (`kernels.ONEDNN_OVER_MKL`) and
the model's `matmul` is "auto", those products are oneDNN's, with the bias and ReLU in the same call (below it
oneDNN's fixed cost of about 25 us a call, and on two threads its split of few rows, lose to MKL,
docs/performance.md). The first and last layers' narrow products alone would be faster on MKL at 64 rows (16
against 32 us), but MKL's rows are not batch-invariant: all the products are oneDNN's, so that an agent's s2
does not depend on the others."""


class _CompiledWeights:
    """What the compiled inference steps read: the model's weights laid out for `online_kernels`, made again
    whenever a parameter has changed (torch's version counters), so that a model trained between transitions is
    read as it is now."""

    def __init__(self, model: APC, cfg: InferenceConfig, who: str):
        if not one_agent_path_fits(model, cfg):
            raise ApclabError(f"{who}: needs the basis variant on the CPU in fp32 or fp64, products in fp32 and "
                              "inference.gradient = 'analytic'")
        from apclab import online_kernels  # numba compiles (or loads its cache) on first use

        self._kernels = online_kernels
        self.model, self.cfg = model, cfg
        self.dtype = next(model.parameters()).detach().numpy().dtype
        # detached views share each parameter's version counter and read it at half a parameter's cost
        self._watched = [p.detach() for p in model.parameters()]
        self._versions: tuple[int, ...] | None = None
        self._acts = np.empty((model.cfg.hyper_layers, model.cfg.hyper_hidden), dtype=self.dtype)

    def _layout(self) -> bool:
        """The weights as the kernel reads them, again if any parameter changed since the last time (then True)."""
        versions = tuple(map(_VERSION, self._watched))
        if versions == self._versions:
            return False
        layers = self.model.hypernet.linears
        ws = [layer.weight.detach().numpy() for layer in layers]
        bs = [layer.bias.detach().numpy() for layer in layers]
        hidden, n_hid = self.model.cfg.hyper_hidden, len(layers) - 2
        w_hid = np.stack(ws[1:-1]) if n_hid else np.empty((0, hidden, hidden), self.dtype)
        b_hid = np.stack(bs[1:-1]) if n_hid else np.empty((0, hidden), self.dtype)
        # copies (W^T, a row per input unit, for the forward pass and the gradient alike; M as (A, n, n, K), K
        # values to a cell, `BasisTransition.by_cells`): what the kernel reads changes only here
        transition = self.model.transition
        m_t = transition.by_cells().numpy().reshape(transition.n_actions, transition.obs_dim, transition.obs_dim, -1)
        self._weights = (np.ascontiguousarray(ws[0].T), bs[0].copy(),
                         np.ascontiguousarray(w_hid.transpose(0, 2, 1)), b_hid, np.ascontiguousarray(ws[-1].T),
                         bs[-1].copy(), m_t)
        self._versions = versions
        return True

class OneAgentS2Inference(_CompiledWeights):
    """`S2Inference` for one episode of the basis variant with the analytic gradient, as one compiled call.

    The same steps (eq. 1-2: the hypernet's forward, `BasisTransition.error_grad`, `Hypernet.input_grad`,
    Adam) for the one transition at a time of an online agent, where the arrays are vectors of a few hundred
    values and torch's dispatch (about 20 us an op here) is most of the time: `online_kernels.inference_steps`
    runs a whole step in one numba call (docs/performance.md has the times). Same s2 as `S2Inference` to
    rounding (tests/test_inference.py).
    """

    def __init__(self, model: APC, cfg: InferenceConfig):
        super().__init__(model, cfg, "OneAgentS2Inference")
        n_basis, obs_dim = model.transition.n_basis, model.obs_dim
        self._u_now = np.empty((1, obs_dim, n_basis), dtype=self.dtype)
        self._u = np.empty((0, obs_dim, n_basis), dtype=self.dtype)  # window "seen": inputs, targets so far
        self._targets = np.empty((0, obs_dim), dtype=self.dtype)
        self.restart()

    def restart(self) -> None:
        """A new episode: s2 back to the prior 0, Adam's state and the seen transitions to none (the weights'
        layout is kept)."""
        self.s2 = np.zeros(self.model.cfg.d, dtype=self.dtype)
        self._m = np.zeros_like(self.s2)  # Adam first moment
        self._v = np.zeros_like(self.s2)  # Adam second moment
        self._k = 0
        self._t = 0

    def _remember(self, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Window `seen`: room for the newest transition (its target written here, its inputs by the kernel); the
        inputs and targets of all so far, (t, n, K), (t, n)."""
        if self._t == len(self._u):  # grow by doubling: appending stays O(1) a transition
            cap = max(16, 2 * len(self._u))
            u, targets = np.empty((cap, *self._u.shape[1:]), self.dtype), np.empty((cap, target.size), self.dtype)
            u[: self._t], targets[: self._t] = self._u[: self._t], self._targets[: self._t]
            self._u, self._targets = u, targets
        self._targets[self._t] = target
        self._t += 1
        return self._u[: self._t], self._targets[: self._t]

    def observe(self, s_t: np.ndarray, a_t: int, s_next: np.ndarray) -> np.ndarray:
        """One transition: s_t (n,), a_t, s_next (n,) -> s2 (d,) after `steps_per_transition` steps (updated in
        place by the next call: copy it to keep it)."""
        c = self.cfg
        self._layout()
        s = np.asarray(s_t, dtype=self.dtype).reshape(-1)
        target = np.asarray(s_next, dtype=self.dtype).reshape(1, -1)
        n, actions, a = self.model.obs_dim, self.model.n_actions, int(a_t)
        if s.size != n or target.size != n or not 0 <= a < actions:  # the kernel does not check bounds
            raise ApclabError(f"OnlineInference.observe: needs observations of {n} values and an action in "
                              f"0..{actions - 1}, got {s.size} and {target.size} values, action {a}")
        u, targets = self._remember(target[0]) if c.window == "seen" else (self._u_now, target)
        self._k = self._kernels.inference_steps(
            self.s2, self._m, self._v, self._k, *self._weights, s, a, u, targets, c.lam, c.eta,
            c.adam_beta1, c.adam_beta2, c.adam_eps, c.steps_per_transition, self._acts)
        return self.s2


class AgentsS2Inference(_CompiledWeights):
    """`OneAgentS2Inference` for N agents at once (window `current`), each agent with its own Adam state and step
    count, so that its s2 is the one it would have alone, whenever it started.

    Below `GEMM_AGENTS` agents one compiled call takes every agent's newest transition, one agent after the
    other (bit for bit `OneAgentS2Inference`'s s2). From `GEMM_AGENTS` on, each hypernet layer is one product of
    all N agents' rows (`torch.mm` into buffers held here: N rows share each weight read, on torch's threads),
    and the compiled kernels do what lies between (biases and ReLUs, the basis inputs and error gradients, Adam;
    one-hot observations read their rows of M in place, `online_kernels.gathered_error_grads`, bit for bit the
    inputs built): the same s2 to rounding. From `ONEDNN_AGENTS` agents a thread on, on CPUs where oneDNN's
    products are the faster, the products are oneDNN's, biases and ReLUs inside them; oneDNN rounds a row the
    same whatever rows share its product, so an agent's s2 is then bitwise the same whatever the number of
    agents or threads (MKL's differs in the last bit). Against `S2Inference` all agree to rounding
    (tests/test_inference.py)."""

    def __init__(self, model: APC, cfg: InferenceConfig, agents: int):
        super().__init__(model, cfg, "AgentsS2Inference")
        if cfg.window != "current" or cfg.final_steps:
            raise ApclabError("AgentsS2Inference: needs inference.window = 'current' and no final_steps")
        d, n_basis, obs_dim = model.cfg.d, model.transition.n_basis, model.obs_dim
        self.s2 = np.zeros((agents, d), dtype=self.dtype)
        self._m, self._v = np.zeros_like(self.s2), np.zeros_like(self.s2)  # Adam's moments
        self._k = np.zeros(agents, dtype=np.int64)  # each agent's Adam step count
        self.gemm = agents >= GEMM_AGENTS
        # whether oneDNN may take the products (it does from ONEDNN_AGENTS agents a thread on)
        self.onednn = (self.gemm and model.cfg.matmul == "auto" and self.dtype == np.float32
                       and kernels.ONEDNN_OVER_MKL)
        if not self.gemm:
            self._u = np.empty((1, obs_dim, n_basis), dtype=self.dtype)
            return
        widths = [d] + [model.cfg.hyper_hidden] * model.cfg.hyper_layers + [n_basis]
        # each layer's output, and the gradient at each layer's input (index 0: s2's), N rows each, with torch
        # views of the same memory for the products
        self._z = [np.empty((agents, w), self.dtype) for w in widths[1:]]
        self._g = [np.empty((agents, w), self.dtype) for w in widths[:-1]]
        self._g_w = np.empty((agents, n_basis), self.dtype)
        self._u = np.empty((agents, obs_dim, n_basis), self.dtype)
        self._rows = np.empty((agents, 1), np.int64)  # one-hot s_t: the row of M each picks
        self._tz, self._tg = [torch.from_numpy(z) for z in self._z], [torch.from_numpy(g) for g in self._g]
        self._ts2, self._tg_w = torch.from_numpy(self.s2), torch.from_numpy(self._g_w)

    def restart(self, rows: np.ndarray | torch.Tensor | None = None) -> None:
        """New episodes in `rows` (indices or a bool mask; all agents if None): their s2 back to the prior 0 and
        their Adam state to none, the others going on."""
        rows = slice(None) if rows is None else np.asarray(rows)
        for x in (self.s2, self._m, self._v, self._k):
            x[rows] = 0

    def _checked(self, s_t: np.ndarray, a_t: int | np.ndarray, s_next: np.ndarray, rows: int):
        """The transitions as the kernel reads them, (rows, n), (rows,), (rows, n), checked: it does not check
        bounds."""
        n, actions = self.model.obs_dim, self.model.n_actions
        s, target = np.asarray(s_t, dtype=self.dtype), np.asarray(s_next, dtype=self.dtype)
        if s.size != rows * n or target.size != rows * n:
            raise ApclabError(f"OnlineInference.observe: needs {rows} agents' observations of {n} values, got "
                              f"arrays of shapes {s.shape} and {target.shape}")
        s, target = s.reshape(rows, n), target.reshape(rows, n)
        a = np.asarray(a_t, dtype=np.int64).reshape(-1)  # as the torch batch takes them
        if a.size != rows or not bool(((a >= 0) & (a < actions)).all()):
            raise ApclabError(f"OnlineInference.observe: needs an action in 0..{actions - 1} for each of {rows} "
                              f"agents, got {a.tolist()}")
        return s, a, target

    def observe(self, s_t: np.ndarray, a_t: np.ndarray, s_next: np.ndarray) -> np.ndarray:
        """One transition per agent: s_t (N, n), a_t (N,), s_next (N, n) -> s2 (N, d) (updated in place by the
        next call: copy it to keep it)."""
        c = self.cfg
        if self._layout() and self.gemm:  # each layer's W^T (in, out) and W (out, in), one for the forward product
            # and the other for the gradient's (which is which: the kernel's), and its bias
            w_in_t, b_in, w_hid_t, b_hid, w_out_t, b_out, _ = self._weights
            pairs = [(w_in_t, b_in), *zip(w_hid_t, b_hid, strict=True), (w_out_t, b_out)]
            self._layers = [(torch.from_numpy(w), torch.from_numpy(w.T.copy()), b) for w, b in pairs]
            self._biases = [torch.from_numpy(b) for _, b in pairs]
        s, a, target = self._checked(s_t, a_t, s_next, len(self.s2))
        if not self.gemm:
            self._kernels.agents_inference_steps(
                self.s2, self._m, self._v, self._k, *self._weights, s, a, target, c.lam, c.eta, c.adam_beta1,
                c.adam_beta2, c.adam_eps, c.steps_per_transition, self._acts, self._u)
            return self.s2
        kern, last = self._kernels, len(self._layers) - 1
        cells = self._weights[-1].reshape(-1, *self._u.shape[1:])  # M as (A n, n, K)
        # one-hot s_t (the gridworld's): each agent's inputs are the row of M its cell picks, read in place
        one_hot = kern.one_hot_rows(s, a, self.model.n_actions, self._rows[:, 0])
        if not one_hot:
            kern.agents_lower_inputs(s, self._weights[-1], a, self._u)
        onednn = self.onednn and len(self.s2) >= ONEDNN_AGENTS * torch.get_num_threads()
        for _ in range(c.steps_per_transition):
            x = self._ts2
            for i, (w_t, w, b) in enumerate(self._layers):  # forward: z_i = ReLU(z_{i-1} W_i^T + b_i), w the last
                if onednn:
                    self._tz[i].copy_(linear(x, w, self._biases[i], i < last))
                else:
                    torch.mm(x, w_t, out=self._tz[i])
                    kern.add_bias(self._z[i], b, i < last)
                x = self._tz[i]
            if one_hot:
                kern.gathered_error_grads(self._z[last], self._rows, cells, target[:, None], 1.0, self._g_w)
            else:
                kern.agents_error_grads(self._z[last], self._u, target, self._g_w)
            g = self._tg_w
            for i in range(last, -1, -1):  # back to s2, through each layer's inputs' ReLU
                if onednn:  # g W_i = g (W_i^T)^T, oneDNN's product of g and V = W_i^T
                    self._tg[i].copy_(linear(g, self._layers[i][0]))
                else:
                    torch.mm(g, self._layers[i][1], out=self._tg[i])
                if i:
                    kern.through_relu(self._g[i], self._z[i - 1])
                g = self._tg[i]
            kern.agents_adam(self.s2, self._m, self._v, self._k, self._g[0], 2.0, c.lam, c.eta, c.adam_beta1,
                             c.adam_beta2, c.adam_eps)
        return self.s2


def one_agent_path_fits(model: APC, cfg: InferenceConfig) -> bool:
    """Whether `OneAgentS2Inference` computes what `S2Inference` would for one episode of `model` under `cfg`."""
    param = next(model.parameters())
    return (isinstance(model.transition, BasisTransition) and cfg.gradient == "analytic"
            and model.hypernet.precision == "fp32" and param.device.type == "cpu"
            and param.dtype in (torch.float32, torch.float64))


def infer(
    model: APC, obs: torch.Tensor, actions: torch.Tensor, cfg: InferenceConfig, trajectory: bool = False
) -> torch.Tensor:
    """s2 for each episode after its T transitions: obs (B, T+1, n), actions (B, T) -> (B, d).

    With `trajectory=True`, returns every intermediate estimate: (B, T+1, d), index 0 being the prior s2 = 0
    (and, with `cfg.final_steps`, the settled estimate after them: (B, T+2, d)).
    """
    state = S2Inference(model, cfg, obs.shape[0], obs.device)
    path = [state.s2]
    for t in range(actions.shape[1]):
        path.append(state.observe_batch(obs[:, t], actions[:, t], obs[:, t + 1]))
    if cfg.final_steps:
        path.append(state.settle(cfg.final_steps))
    return torch.stack(path, dim=1) if trajectory else path[-1]


class OnlineInference:
    """s2 inside a control loop: `observe(s_t, a_t, s_next)` updates and returns s2, for one agent or, with
    `agents=N`, for N agents at once (a vector env), each on its own episode.

    >>> online = OnlineInference(model, cfg.inference)
    >>> s2 = online.observe(obs, action, next_obs)   # numpy (d,)
    >>> many = OnlineInference(model, cfg.inference, agents=8)
    >>> s2 = many.observe(obs, actions, next_obs)    # (8, n), (8,), (8, n) -> numpy (8, d)
    >>> many.reset([3])                               # agent 3 starts a new episode; the others go on

    One agent of the basis variant runs on `OneAgentS2Inference` (one compiled call a step), and so do up to
    N agents with window `current` (`AgentsS2Inference`: compiled calls for all at once); everything else on
    `S2Inference`, with the same s2 to rounding. With N agents every agent's s2 is the one it would have alone
    (to rounding), whenever each started.
    Restarting some agents while the others go on needs `window = "current"` (S2Inference.restart).
    """

    def __init__(self, model: APC, cfg: InferenceConfig, agents: int | None = None):
        if agents is not None and agents < 1:
            raise ApclabError(f"OnlineInference: agents must be >= 1, got {agents}")
        self.model, self.cfg, self.agents = model, cfg, agents
        self._state: S2Inference | OneAgentS2Inference | AgentsS2Inference | None = None
        self.reset()

    def reset(self, agents: np.ndarray | list[int] | None = None) -> None:
        """Forget the episode: s2 back to the prior 0 (e.g. on entering a new room); with `agents` (indices, or a
        bool mask over the N agents) only theirs."""
        compiled = one_agent_path_fits(self.model, self.cfg)
        if agents is None:
            if isinstance(self._state, (OneAgentS2Inference, AgentsS2Inference)):
                self._state.restart()
            elif self.agents is None and compiled:
                self._state = OneAgentS2Inference(self.model, self.cfg)
            elif (compiled and self.agents is not None and self.cfg.window == "current"
                  and not self.cfg.final_steps):
                self._state = AgentsS2Inference(self.model, self.cfg, self.agents)
            else:
                self._state = S2Inference(self.model, self.cfg, self.agents or 1, next(self.model.parameters()).device)
            return
        if self.agents is None:
            raise ApclabError("OnlineInference.reset(agents): this inference is for one agent; make it with "
                              "agents=N to restart some of N")
        rows = np.asarray(agents)
        if rows.size:
            self._state.restart(rows if isinstance(self._state, AgentsS2Inference) else torch.as_tensor(rows))

    @property
    def s2(self) -> np.ndarray:
        """The current s2: (d,) for one agent, (N, d) for N."""
        if isinstance(self._state, (OneAgentS2Inference, AgentsS2Inference)):
            return self._state.s2.copy()
        s2 = self._state.s2.numpy().copy()
        return s2[0] if self.agents is None else s2

    def observe(self, s_t: np.ndarray, a_t: int | np.ndarray, s_next: np.ndarray) -> np.ndarray:
        """One transition `(s_t, a_t, s_next)` per agent (observations as arrays, or anything `np.asarray`
        takes; for N agents their rows): `steps_per_transition` inference steps on its prediction error.
        Returns the updated s2, (d,) or (N, d)."""
        if isinstance(self._state, (OneAgentS2Inference, AgentsS2Inference)):
            return self._state.observe(s_t, a_t, s_next).copy()
        n = self.agents or 1
        dtype = self._state.s2.dtype
        s = torch.as_tensor(np.asarray(s_t), dtype=dtype).reshape(n, -1)
        s1 = torch.as_tensor(np.asarray(s_next), dtype=dtype).reshape(n, -1)
        a = torch.as_tensor(np.asarray(a_t, dtype=np.int64).reshape(n))
        self._state.observe_batch(s, a, s1)
        return self.s2
