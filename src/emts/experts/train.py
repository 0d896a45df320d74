"""Training and evaluation of an expert intention encoder against the frozen skill decoder.

Windows: every ``stride``-th step t of an episode with a full horizon (``t + T <= L``) gives
``(obs[t], speed[t], actions[t:t+T])``. Episodes are split into train and validation by a hash
of (scenario, seed), so no window of a validation episode is ever trained on.

Reported (``metrics``, also stored in the checkpoint):

* ``val_mse``: mean squared action error ``decode(encoder(o), v0).actions`` vs the expert's next
  T actions on validation windows (the paper's loss);
* ``oracle_mse``: the best any latent can do with this decoder: ``z*`` per window found by
  gradient descent (Adam in atanh space, several starts) through the frozen decoder;
* ``repeat_first_mse``: holding the expert's first action for T steps (an oracle-ish constant
  baseline: it knows a_t), ``mean_action_mse``: the training set's mean window;
* ``sigma``: the fitted spread of the density (see :mod:`emts.experts.encoder`).
"""

from __future__ import annotations

import csv
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from emts.config import param
from emts.errors import UserError
from emts.experts.encoder import (  # noqa: F401 (also imported from here)
    Windows,
    _batched,
    decoder_sha,
    freeze_decoder,
    oracle_latents,
    resolve_decoder,
)


@dataclass(frozen=True)
class EncoderTrainConfig:
    epochs: int = param(15, "passes over the training windows", low=1, high=10000)
    batch_size: int = param(128, "windows per step", low=1, high=8192)
    lr: float = param(1e-3, "AdamW learning rate (cosine decay to 5 %)", low=1e-6, high=1.0)
    weight_decay: float = param(1e-2, "AdamW weight decay", low=0.0, high=1.0)
    hidden: int = param(128, "width of the encoder MLP", low=8, high=2048)
    dropout: float = param(0.2, "dropout on the CNN features and the hidden layer (training only)", low=0.0, high=0.9)
    shift_px: int = param(2, "augmentation: random translation of the training views by up to this many pixels", low=0, high=20)
    stride: int = param(2, "steps between training window starts", low=1, high=100)
    val_stride: int = param(3, "steps between validation window starts", low=1, high=100)
    val_share: float = param(0.2, "share of episodes held out for validation (split by episode)", low=0.0, high=0.9)
    oracle_starts: int = param(4, "gradient-descent starts per window for the best-latent oracle", low=1, high=64)
    oracle_steps: int = param(150, "Adam steps of the best-latent oracle", low=1, high=10000)
    brake_weight: float = param(1.0, "loss weight of braking windows (mean throttle below brake_threshold): "
                                "braking is 2-4 % of highway windows, so plain MSE barely learns it", low=0.0, high=1000.0)
    brake_threshold: float = param(-0.1, "mean throttle below which a window counts as braking", low=-1.0, high=1.0)
    failure_drop_steps: int = param(0, "outcome-aware data: drop training windows that start within this many "
                                    "steps of an episode's end by a crash or leaving the road (0: keep all)", low=0,
                                    high=100000)
    seed: int = param(0, "seed of initialisation and batching", low=0)
    threads: int = param(1, "torch CPU threads", low=1, high=256)


def is_validation(scenario: str, seed: int, share: float) -> bool:
    return (zlib.crc32(f"{scenario}:{int(seed)}".encode()) & 0xFFFFFFFF) / 2 ** 32 < share


def episode_windows(ep: dict, T: int, stride: int, failure_drop_steps: int = 0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Windows of an episode; in a mixed-control episode only those the expert drove throughout;
    in a noise-injected one, labelled with the expert's own actions.

    ``failure_drop_steps``: in an episode that ended by a crash or out of road, windows starting
    within that many steps of the end are dropped (what led into the failure is not imitated)."""
    L = int(ep["length"])
    starts = np.arange(0, L - T + 1, stride)
    if failure_drop_steps and (bool(ep.get("crash", False)) or bool(ep.get("out_of_road", False))):
        starts = starts[starts < L - failure_drop_steps]
    if "expert_control" in ep and len(starts):
        c = np.concatenate([[0], np.cumsum(np.asarray(ep["expert_control"], np.int64))])
        starts = starts[c[starts + T] - c[starts] == T]
    labels = ep.get("expert_actions", ep["actions"])  # noise-injected data: what the expert asked for
    acts = np.stack([labels[t:t + T] for t in starts]) if len(starts) else np.zeros((0, T, 2), np.float32)
    return ep["obs"][starts], ep["speed_mps"][starts], acts, starts


def load_windows(dirs: Sequence[str | Path], T: int, cfg: EncoderTrainConfig, progress: bool = True,
                 require_train: bool = True) -> tuple[Windows, Windows, dict[str, Any]]:
    """Train and validation windows pooled over datasets of one expert."""
    from tqdm import tqdm

    from emts.experts.demos import load_demonstrations

    dsets = [load_demonstrations(d) for d in dirs]  # npz or Minari
    experts = sorted({d.expert for d in dsets})
    if len(experts) != 1:
        raise UserError(f"one encoder per expert: the datasets hold {experts}; pass the datasets of one expert")
    parts: dict[str, list] = {"train": [], "val": []}
    split: dict[str, dict[str, list[int]]] = {}
    total = sum(len(d) for d in dsets)
    bar = tqdm(total=total, desc="loading episodes", unit="ep", disable=not progress, dynamic_ncols=True)
    for d in dsets:
        val_seeds = [s for s in d.seeds if is_validation(d.scenario, s, cfg.val_share)]
        if 0 < cfg.val_share < 1 and not val_seeds and len(d.seeds) > 1:
            val_seeds = [d.seeds[-1]]
        split.setdefault(d.scenario, {"train": [], "val": []})
        for s in d.seeds:
            ep = d.load(s)
            which = "val" if s in val_seeds else "train"
            o, v, a, t = episode_windows(ep, T, cfg.val_stride if which == "val" else cfg.stride,
                                         cfg.failure_drop_steps if which == "train" else 0)
            if len(t):
                parts[which].append((o, v, a, np.full(len(t), d.scenario), np.full(len(t), s), t))
            split[d.scenario][which].append(int(s))
            bar.update(1)
    bar.close()

    def cat(items) -> Windows:
        if not items:
            return Windows(torch.zeros((0, 5, 84, 84), dtype=torch.uint8), torch.zeros(0), torch.zeros((0, T, 2)),
                           np.zeros(0, str), np.zeros(0, int), np.zeros(0, int))
        return Windows(torch.from_numpy(np.concatenate([i[0] for i in items])),
                       torch.from_numpy(np.concatenate([i[1] for i in items]).astype(np.float32)),
                       torch.from_numpy(np.concatenate([i[2] for i in items]).astype(np.float32)),
                       np.concatenate([i[3] for i in items]), np.concatenate([i[4] for i in items]),
                       np.concatenate([i[5] for i in items]))

    train, val = cat(parts["train"]), cat(parts["val"])
    if len(train) == 0 and require_train:
        raise UserError(f"no training windows of {T} steps in {[str(d) for d in dirs]}; collect more episodes")
    info = {"expert": experts[0], "datasets": [str(d.root) for d in dsets], "split": split,
            "train_windows": len(train), "val_windows": len(val)}
    return train, val, info


@torch.no_grad()
def predict(bank, w: Windows, bs: int = 512) -> torch.Tensor:
    """Latents ``[M, d]`` of a one-expert bank on windows."""
    bank.eval()
    out = [bank(w.obs[s], w.speed[s])[:, 0] for s in _batched(len(w), bs)]
    return torch.cat(out) if out else torch.zeros((0, bank.latent_dim))


def action_mse(decoder, z: torch.Tensor, w: Windows, bs: int = 2048) -> torch.Tensor:
    """Per-window MSE ``[M]`` of decoded actions vs the window's actions."""
    with torch.no_grad():
        out = [(decoder.actions(z[s], w.speed[s]) - w.actions[s]).pow(2).mean((-1, -2)) for s in _batched(len(w), bs)]
    return torch.cat(out) if out else torch.zeros(0)


def evaluate_encoder(bank, decoder, train: Windows | None, val: Windows, cfg: EncoderTrainConfig,
                     mean_window: torch.Tensor | None = None) -> dict[str, Any]:
    """Validation metrics of a one-expert bank (see the module docstring)."""
    from emts.experts.encoder import SIGMA_MAX, SIGMA_MIN, _atanh

    mu = predict(bank, val)
    mse = action_mse(decoder, mu, val)
    z_star, oracle = oracle_latents(decoder, val, cfg.oracle_starts, cfg.oracle_steps, init=mu, seed=cfg.seed)
    first = val.actions[:, :1].expand_as(val.actions)
    repeat_first = (first - val.actions).pow(2).mean((-1, -2))
    if mean_window is None:
        mean_window = train.actions.mean(0) if train is not None and len(train) else val.actions.mean(0)
    mean_act = (mean_window[None] - val.actions).pow(2).mean((-1, -2))
    resid = _atanh(z_star) - _atanh(mu)
    sigma = resid.pow(2).mean(0).sqrt().clamp(SIGMA_MIN, SIGMA_MAX) if len(val) else torch.full((decoder.latent_dim,), 0.5)
    per_scenario = {}
    for sc in sorted(set(val.scenario.tolist())):
        sel = torch.as_tensor(val.scenario == sc)
        per_scenario[sc] = {"windows": int(sel.sum()), "val_mse": float(mse[sel].mean()), "oracle_mse": float(oracle[sel].mean())}
    return {
        "val_windows": len(val), "val_mse": float(mse.mean()), "oracle_mse": float(oracle.mean()),
        "repeat_first_mse": float(repeat_first.mean()), "mean_action_mse": float(mean_act.mean()),
        "val_mse_throttle": float(((decoder.actions(mu, val.speed) - val.actions)[..., 0] ** 2).mean()) if len(val) else 0.0,
        "val_mse_steer": float(((decoder.actions(mu, val.speed) - val.actions)[..., 1] ** 2).mean()) if len(val) else 0.0,
        "sigma": sigma.tolist(), "per_scenario": per_scenario, "mean_window": mean_window.tolist(),
    }


def window_weights(w: Windows, cfg: EncoderTrainConfig) -> torch.Tensor:
    """Loss weight per window ``[M]``: ``brake_weight`` for braking windows, 1 otherwise."""
    braking = w.actions[..., 0].mean(-1) < cfg.brake_threshold
    return torch.where(braking, torch.tensor(float(cfg.brake_weight)), torch.tensor(1.0))


def train_encoder(train: Windows, val: Windows, decoder, cfg: EncoderTrainConfig, log_csv: str | Path | None = None,
                  progress: bool = True):
    """Fit a one-expert :class:`EncoderBank` with the decoder frozen; returns ``(bank, history)``.

    The decoder's parameters are never updated (``requires_grad`` off, no optimiser holds them);
    the best epoch on validation MSE is kept.
    """
    from tqdm import tqdm

    from emts.experts.encoder import EncoderBank
    from emts.utils.io import atomic_path

    from emts.utils.torchsetup import setup_torch
    setup_torch(cfg.threads)
    torch.manual_seed(cfg.seed)
    decoder = freeze_decoder(decoder)
    bank = EncoderBank(1, decoder.latent_dim, cfg.hidden, cfg.dropout)
    opt = torch.optim.AdamW(bank.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, -(-len(train) // cfg.batch_size))
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(k, total) / total)))
    g = torch.Generator().manual_seed(cfg.seed)
    weights = window_weights(train, cfg)
    history: list[dict[str, float]] = []
    best_state, best_val = None, float("inf")
    bar = tqdm(range(cfg.epochs), desc="encoder", unit="epoch", disable=not progress, dynamic_ncols=True)
    t0 = time.perf_counter()
    for epoch in bar:
        bank.train()
        perm = torch.randperm(len(train), generator=g)
        tot, cnt = 0.0, 0
        for s in _batched(len(train), cfg.batch_size):
            idx = perm[s]
            obs = train.obs[idx]
            if cfg.shift_px:
                dy, dx = (int(v) for v in torch.randint(-cfg.shift_px, cfg.shift_px + 1, (2,), generator=g))
                obs = torch.roll(obs, (dy, dx), dims=(2, 3))
            z = bank(obs, train.speed[idx])[:, 0]
            per_window = (decoder.actions(z, train.speed[idx]) - train.actions[idx]).pow(2).mean((-1, -2))
            w = weights[idx]
            loss = (w * per_window).sum() / w.sum().clamp_min(1e-8)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
            cnt += len(idx)
        train_mse = tot / max(cnt, 1)
        val_mse = float(action_mse(decoder, predict(bank, val), val).mean()) if len(val) else train_mse
        row = {"epoch": epoch + 1, "train_mse": train_mse, "val_mse": val_mse, "lr": opt.param_groups[0]["lr"],
               "seconds": time.perf_counter() - t0}
        history.append(row)
        if val_mse < best_val:
            best_val, best_state = val_mse, {k: v.clone() for k, v in bank.state_dict().items()}
        bar.set_postfix(train=f"{train_mse:.4f}", val=f"{val_mse:.4f}")
        if log_csv is not None:
            with atomic_path(log_csv) as tmp:
                with open(tmp, "w", newline="") as fh:
                    wr = csv.DictWriter(fh, fieldnames=list(row))
                    wr.writeheader()
                    wr.writerows(history)
    bar.close()
    if best_state is not None:
        bank.load_state_dict(best_state)
    return bank.eval(), history


def run_training(dirs: Sequence[str], out: str | Path, cfg: EncoderTrainConfig, decoder_path: str | None = None,
                 progress: bool = True) -> dict[str, Any]:
    """``emts experts train``: load windows, train, evaluate, fit the spread, save checkpoint + logs."""
    from emts.experts.encoder import save_encoder
    from emts.utils.io import atomic_write_json

    from emts.utils.torchsetup import setup_torch
    setup_torch(cfg.threads)
    decoder = resolve_decoder(decoder_path)
    before = decoder_sha(decoder)
    train, val, info = load_windows(dirs, decoder.horizon, cfg, progress)
    out = Path(out)
    log_csv = out.with_suffix(".train.csv")
    bank, history = train_encoder(train, val, decoder, cfg, log_csv, progress)
    if decoder_sha(decoder) != before:  # cannot happen: the decoder is frozen; guard the claim anyway
        raise RuntimeError("skill decoder parameters changed during encoder training")
    metrics = evaluate_encoder(bank, decoder, train, val if len(val) else train, cfg)
    from emts.config import to_dict

    meta = {"expert": info["expert"], "decoder_sha": before, "decoder_path": decoder_path or "default",
            "horizon": decoder.horizon, "train_config": to_dict(cfg), "data": info, "metrics": metrics,
            "history": history[-1] if history else {}}
    save_encoder(out, bank, torch.tensor(metrics["sigma"]), meta)
    atomic_write_json(out.with_suffix(".metrics.json"), {k: v for k, v in meta.items()})
    return meta
