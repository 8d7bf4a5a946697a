"""RLSGA: the snow geese algorithm guided by a policy network (rlsga paper, section 3.2).

A policy network ``pi`` replaces SGA's velocity update. Its input is the
state of one goose, ``s = [x, v, x_b, x_c]`` (position, velocity, best
position, flock centre); its output is the next velocity. The paper's
network is 4-30-30-30-30-30-1 (five hidden layers of 30), so it acts on
one coordinate at a time: the same network, shared by every parameter,
maps ``(x_j, v_j, x_b,j, x_c,j)`` to ``v_j``. It is trained by supervision
on SGA's own behaviour (``l = mean |pi(s) - v_SGA|^2``, Adam, learning
rate 0.005 as in the paper's Table 3): the first ``warmup`` fraction of the
generations is plain SGA (:mod:`trainer.solvers.sga`), and every goose's
state and SGA velocity of those generations are the training samples.
From then on each goose moves by

    ``x <- x + pi(s) + dmig``

with the migration perturbation ``dmig`` (the paper's "behaviour–learning–
perturbation" update): ``a (x_b - x) + b (x_c - x)`` in the V formation
(``phi < pi``; ``a ~ U(-2, 2)``, ``b ~ U(-1.5, 1.5)``), else the straight-line
flight ``(x - x_b) g`` (``g > 0.5``) or its Brownian form
``(x - x_b) g B`` (``g <= 0.5``). With probability ``1 - epsilon`` a goose
uses SGA's velocity instead of the policy's (the paper's ``epsilon`` =
0.9); with ``retrain_every`` those steps become new samples and the
network is trained again. The paper's discount ``gamma`` (0.9) has no
role in the supervised objective it states and is not used.

Everything stays inside the solver's evaluation budget: the warm-up
generations count. Torch runs on the CPU, single-threaded, seeded from the
solver's ``rng``, so the same seed gives the same result.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager

import numpy as np

from .sga import SGASolver

__all__ = ["RLSGASolver", "PolicyNetwork"]


def _torch():
    import torch

    return torch


@contextmanager
def _single_thread():
    """Torch on one thread (deterministic, and no oversubscription of a shared machine)."""
    torch = _torch()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield torch
    finally:
        torch.set_num_threads(threads)


def PolicyNetwork(hidden=(30, 30, 30, 30, 30), n_in: int = 4):
    """The paper's fully connected policy ``4-30-30-30-30-30-1`` (tanh hidden layers, float32)."""
    torch = _torch()
    layers, k = [], n_in
    for h in hidden:
        layers += [torch.nn.Linear(k, h), torch.nn.Tanh()]
        k = h
    layers.append(torch.nn.Linear(k, 1))
    return torch.nn.Sequential(*layers)


class _Policy:
    """The trained network with its input / output standardisation (numpy in, numpy out)."""

    def __init__(self, net, mu_s, sd_s, mu_v, sd_v):
        self.net, self.mu_s, self.sd_s, self.mu_v, self.sd_v = net, mu_s, sd_s, mu_v, sd_v

    def __call__(self, S: np.ndarray) -> np.ndarray:
        with _single_thread() as torch, torch.no_grad():
            z = torch.from_numpy(((S - self.mu_s) / self.sd_s).astype(np.float32))
            out = self.net(z).numpy()[:, 0].astype(np.float64)
        return out * self.sd_v + self.mu_v


class RLSGASolver(SGASolver):
    """SGA with a learned velocity policy.

    Parameters
    ----------
    population, acc_scale, drag, elite
        As :class:`~trainer.solvers.sga.SGASolver`.
    warmup : float
        Fraction of the generations run as plain SGA to collect training samples.
    epsilon : float
        Probability that a goose follows the policy (else SGA's velocity).
    hidden : tuple of int
        Hidden layer widths (paper: five of 30).
    lr : float
        Adam learning rate (paper 0.005).
    train_steps : int
        Mini-batch steps per training.
    batch : int
        Mini-batch size.
    max_samples : int
        Most recent samples kept for training.
    retrain_every : int or None
        Retrain every this many generations after the warm-up (None: once).
    migration : {"paper", "sga"}
        ``paper``: ``x + pi(s) + dmig`` as in section 3.2 (default);
        ``sga``: SGA's own position update with the policy's velocity (an
        ablation: only the velocity update is replaced).
    """

    name = "rlsga"

    def __init__(
        self,
        population: int = 100,
        acc_scale: float = 1e-2,
        drag: float = 1.29,
        elite: float = 0.2,
        warmup: float = 0.25,
        epsilon: float = 0.9,
        hidden=(30, 30, 30, 30, 30),
        lr: float = 5e-3,
        train_steps: int = 300,
        batch: int = 1024,
        max_samples: int = 50_000,
        retrain_every: int | None = None,
        migration: str = "paper",
    ):
        if migration not in ("paper", "sga"):
            raise ValueError(f"migration must be 'paper' or 'sga', got {migration!r}")
        super().__init__(population, acc_scale, drag, elite)
        self.warmup = warmup
        self.epsilon = epsilon
        self.hidden = tuple(hidden)
        self.lr = lr
        self.train_steps = train_steps
        self.batch = batch
        self.max_samples = max_samples
        self.retrain_every = retrain_every
        self.migration = migration

    @staticmethod
    def _states(X, V, xb, xc) -> np.ndarray:
        """Per-coordinate states ``[x, v, x_b, x_c]``, shape (M * n, 4)."""
        M, n = X.shape
        return np.stack([X, V, np.broadcast_to(xb, (M, n)), np.broadcast_to(xc, (M, n))], axis=-1).reshape(-1, 4)

    def _train(self, S, Y, seed: int) -> tuple[_Policy, float]:
        with _single_thread() as torch:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                mu_s, sd_s = S.mean(axis=0), S.std(axis=0) + 1e-12
                mu_v, sd_v = float(Y.mean()), float(Y.std()) + 1e-12
                Zs = torch.from_numpy(((S - mu_s) / sd_s).astype(np.float32))
                Zy = torch.from_numpy(((Y - mu_v) / sd_v).astype(np.float32))[:, None]
                net = PolicyNetwork(self.hidden)
                opt = torch.optim.Adam(net.parameters(), lr=self.lr)
                g = torch.Generator().manual_seed(seed)
                n = Zs.shape[0]
                for _ in range(self.train_steps):
                    idx = torch.randint(0, n, (min(self.batch, n),), generator=g)
                    opt.zero_grad()
                    loss = torch.mean((net(Zs[idx]) - Zy[idx]) ** 2)
                    loss.backward()
                    opt.step()
                with torch.no_grad():
                    full = float(torch.mean((net(Zs) - Zy) ** 2))
                net.eval()
        return _Policy(net, mu_s, sd_s, mu_v, sd_v), full

    def _search(self, obj, rng, n_iter, u0):
        M, n = self.population, u0.size
        X = self._initial(rng, n, u0)
        V = np.zeros((M, n))
        f = obj(X)
        obj.end_iteration()
        t_warm = min(n_iter - 1, max(1, int(round(self.warmup * n_iter))))  # generations 1..t_warm: SGA
        S_buf: list[np.ndarray] = []
        Y_buf: list[np.ndarray] = []
        policy = None
        losses: list[float] = []
        train_s = 0.0
        for t in range(1, n_iter):
            xb = obj.best_u
            xc = X.mean(axis=0)
            phi = rng.uniform(0.0, 2.0 * math.pi)
            V_sga = self.sga_velocity(t, n_iter, X, V, xb, phi)
            if t <= t_warm:
                S_buf.append(self._states(X, V, xb, xc))
                Y_buf.append(V_sga.ravel())
                V = V_sga
                X = self.sga_move(rng, X, V, f, xb, phi)
            else:
                retrain = self.retrain_every and (t - t_warm) % self.retrain_every == 0
                if policy is None or retrain:
                    S = np.concatenate(S_buf)[-self.max_samples :]
                    Y = np.concatenate(Y_buf)[-self.max_samples :]
                    t0 = time.perf_counter()
                    policy, loss = self._train(S, Y, int(rng.integers(2**31 - 1)))
                    train_s += time.perf_counter() - t0
                    losses.append(loss)
                S_t = self._states(X, V, xb, xc)
                V_pol = policy(S_t).reshape(M, n)
                use = rng.random((M, 1)) < self.epsilon
                if self.retrain_every:
                    keep = ~use[:, 0]
                    S_buf.append(S_t.reshape(M, n, 4)[keep].reshape(-1, 4))
                    Y_buf.append(V_sga[keep].ravel())
                V = np.where(use, V_pol, V_sga)
                if self.migration == "paper":
                    X = np.clip(X + V + self._migration(rng, X, xb, xc, phi), 0.0, 1.0)
                else:
                    X = self.sga_move(rng, X, V, f, xb, phi)
            f = obj(X)
            obj.end_iteration()
        return {
            "warmup_generations": t_warm,
            "policy_mse": losses,  # on standardised velocities (1.0 = no better than the mean)
            "train_s": train_s,
            "n_samples": int(sum(len(y) for y in Y_buf)),
        }

    @staticmethod
    def _migration(rng, X, xb, xc, phi: float) -> np.ndarray:
        """The migration perturbation ``dmig`` of the paper's RLSGA update, shape (M, n)."""
        M, n = X.shape
        a = rng.uniform(-2.0, 2.0, (M, 1))
        b = rng.uniform(-1.5, 1.5, (M, 1))
        g = rng.random((M, 1))
        B = rng.standard_normal((M, n))
        if phi < math.pi:
            return a * (xb - X) + b * (xc - X)
        return np.where(g > 0.5, (X - xb) * g, (X - xb) * g * B)
