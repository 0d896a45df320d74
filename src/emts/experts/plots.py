"""Figures of the expert intention encoders and the latent-separability check.

* ``latent_space.png``: the latents of every encoder on the same held-out observations, coloured
  by expert (the paper's Fig. 2b idea); pairwise panels of the latent dimensions (PCA for d > 3).
* ``bev_intentions.png``: held-out bird's-eye views with each expert's decoded intention drawn
  on it (decoder states ``[x, y]``), and the demonstrator's actual next T actions rolled through
  the bicycle model (dashed).
* ``separability.json``: how well a simple classifier tells the experts apart from latents
  (nearest centroid and logistic regression on ``[z, z^2]``, fit on half of the held-out episodes,
  tested on the other half; chance = 1 / N), for three kinds of latents: every encoder on the same
  observations (``same_observations``: what the search sees at one state), each encoder on its own
  expert's held-out demonstrations (``own_demonstrations``), and -- encoder-free -- the best
  latents ``z*`` of the demonstrators' actual next T actions (``best_latents_of_true_actions``:
  whether the intentions themselves are distinct in the decoder's latent space).

Bird's-eye-view geometry: :mod:`emts.envs.bev` (true ego frame, forward up, 1.4 px/m in every
channel; :func:`emts.envs.bev.ego_to_pixel`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from emts.envs.bev import ego_to_pixel

COLORS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def bev_rgb(obs: np.ndarray) -> np.ndarray:
    """A readable RGB picture of a ``[5, 84, 84]`` observation: road grey, ego history white,
    vehicles now / t-5 / t-10 in decreasing red."""
    o = obs.astype(np.float32) / 255.0
    img = np.zeros((84, 84, 3), np.float32)
    img += 0.35 * o[0][..., None]
    for c, w in ((4, 0.35), (3, 0.6), (2, 1.0)):
        img[..., 0] = np.maximum(img[..., 0], w * o[c])
        img[..., 1] = np.where(o[c] > 0.1, img[..., 1] * 0.3, img[..., 1])
        img[..., 2] = np.where(o[c] > 0.1, img[..., 2] * 0.3, img[..., 2])
    img = np.maximum(img, 0.9 * o[1][..., None])
    return np.clip(img, 0, 1)


def _heldout_windows(dirs: Sequence[str], T: int, episodes_per_dataset: int, stride: int = 5, val_share: float = 0.2):
    """Validation-split windows of each dataset: obs, speed, actions, label (dataset expert), episode key."""
    from emts.experts.demos import load_demonstrations
    from emts.experts.train import episode_windows, is_validation

    obs, speed, acts, expert, episode, steps = [], [], [], [], [], []
    for d in dirs:
        ds = load_demonstrations(d)
        seeds = [s for s in ds.seeds if is_validation(ds.scenario, s, val_share)] or ds.seeds[-1:]
        for s in seeds[:episodes_per_dataset]:
            ep = ds.load(s)
            o, v, a, t = episode_windows(ep, T, stride)
            obs.append(o)
            speed.append(v)
            acts.append(a)
            expert += [ds.expert] * len(t)
            episode += [f"{ds.scenario}:{s}"] * len(t)
            steps.append(t)
    return (np.concatenate(obs), np.concatenate(speed).astype(np.float32), np.concatenate(acts).astype(np.float32),
            np.array(expert), np.array(episode), np.concatenate(steps))


def _project(z: np.ndarray) -> tuple[np.ndarray, list[str]]:
    d = z.shape[-1]
    if d <= 3:
        return z, [f"z{i + 1}" for i in range(d)]
    flat = z.reshape(-1, d)
    mu = flat.mean(0)
    _, _, vt = np.linalg.svd(flat - mu, full_matrices=False)
    return (z - mu) @ vt[:3].T, ["PC1", "PC2", "PC3"]


SEGMENT = 6  # consecutive windows (stride 5 steps: 3 s) per segment


def _segments(z: np.ndarray, labels: np.ndarray, groups: np.ndarray, k: int = SEGMENT):
    """Features of k consecutive windows of one episode: mean and std of their latents."""
    feats, ys, gs = [], [], []
    for g in np.unique(groups):
        sel = np.nonzero(groups == g)[0]
        for i in range(0, len(sel) - k + 1, k):
            chunk = z[sel[i:i + k]]
            feats.append(np.concatenate([chunk.mean(0), chunk.std(0)]))
            ys.append(labels[sel[i]])
            gs.append(g)
    return np.asarray(feats), np.asarray(ys), np.asarray(gs)


def separability(feats: np.ndarray, labels: np.ndarray, groups: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """Nearest-centroid and logistic-regression accuracy, fit on half the groups (episodes), tested on the rest."""
    uniq = np.unique(groups)
    rng = np.random.default_rng(seed)
    test_groups = set(rng.permutation(uniq)[: max(1, len(uniq) // 2)].tolist())
    test = np.array([g in test_groups for g in groups])
    if test.all() or not test.any():
        test = np.arange(len(groups)) % 2 == 1
    classes = np.unique(labels)
    y = np.searchsorted(classes, labels)
    xtr, ytr, xte, yte = feats[~test], y[~test], feats[test], y[test]
    cent = np.stack([xtr[ytr == k].mean(0) for k in range(len(classes))])
    nc = float(np.mean(np.argmin(((xte[:, None] - cent[None]) ** 2).sum(-1), 1) == yte))
    # multinomial logistic regression on [z, z^2] (quadratic boundaries), L2 0.001
    def expand(x):
        return torch.as_tensor(np.concatenate([x, x ** 2], -1), dtype=torch.float32)

    Xtr, Xte = expand(xtr), expand(xte)
    m, s = Xtr.mean(0), Xtr.std(0) + 1e-6
    Xtr, Xte = (Xtr - m) / s, (Xte - m) / s
    lin = torch.nn.Linear(Xtr.shape[1], len(classes))
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=200, line_search_fn="strong_wolfe")
    Ytr = torch.as_tensor(ytr)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(lin(Xtr), Ytr) + 1e-3 * lin.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        lr = float((lin(Xte).argmax(1).numpy() == yte).mean())
    return {"classes": classes.tolist(), "fit_samples": int((~test).sum()), "test_samples": int(test.sum()),
            "nearest_centroid_accuracy": nc, "logistic_accuracy": lr, "chance": 1.0 / len(classes)}


def make_plots(out: str | Path, dirs: Sequence[str], encoders: Sequence[str] | None = None, decoder_path: str | None = None,
               episodes_per_dataset: int = 6, seed: int = 0, n_bev: int = 6) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from emts.experts.encoder import ExpertEnsemble
    from emts.experts.train import resolve_decoder
    from emts.motion.bicycle import initial_state, rollout_np
    from emts.utils.io import atomic_path, atomic_write_json

    from emts.utils.torchsetup import setup_torch
    setup_torch(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ens = ExpertEnsemble.load(encoders) if encoders else ExpertEnsemble.load_default()
    dec = resolve_decoder(decoder_path)
    obs, speed, acts, demo, episode, steps = _heldout_windows(dirs, dec.horizon, episodes_per_dataset)
    lat = torch.cat([ens.latents(torch.from_numpy(obs[i:i + 256]), torch.from_numpy(speed[i:i + 256]))
                     for i in range(0, len(obs), 256)]).numpy()  # [M, N, d]
    M, N, d = lat.shape

    # -- separability -------------------------------------------------------------------------
    same_obs = separability(lat.reshape(M * N, d), np.repeat(np.array(ens.names)[None], M, 0).reshape(-1),
                            np.repeat(episode[:, None], N, 1).reshape(-1), seed)
    own_rows = [(i, ens.names.index(e)) for i, e in enumerate(demo) if e in ens.names]
    own = None
    if own_rows:
        idx = np.array(own_rows)
        own = separability(lat[idx[:, 0], idx[:, 1]], np.array(ens.names)[idx[:, 1]], episode[idx[:, 0]], seed)
    # encoder-free: the best latents of the demonstrators' true next T actions
    from emts.experts.train import Windows, oracle_latents

    w = Windows(torch.from_numpy(obs), torch.from_numpy(speed), torch.from_numpy(acts), episode, np.zeros(M, int),
                np.zeros(M, int))
    z_star, z_mse = oracle_latents(dec, w, starts=4, steps=150, seed=seed)
    true_int = separability(z_star.numpy(), demo, episode, seed)
    true_int["oracle_mse"] = float(z_mse.mean())
    # styles show over a few seconds: mean and spread of the latents over SEGMENT consecutive windows
    seg_own = seg_true = None
    if own_rows:
        f_own, y_own, g_own = _segments(lat[idx[:, 0], idx[:, 1]], np.array(ens.names)[idx[:, 1]], episode[idx[:, 0]])
        seg_own = separability(f_own, y_own, g_own, seed) if len(f_own) > 10 else None
    f_t, y_t, g_t = _segments(z_star.numpy(), demo, episode)
    seg_true = separability(f_t, y_t, g_t, seed) if len(f_t) > 10 else None
    result = {"encoders": ens.names, "windows": int(M), "datasets": list(map(str, dirs)),
              "same_observations": same_obs, "own_demonstrations": own, "best_latents_of_true_actions": true_int,
              "segment_windows": SEGMENT, "segment_seconds": SEGMENT * 0.5,
              "own_demonstrations_segments": seg_own, "best_latents_of_true_actions_segments": seg_true}
    atomic_write_json(out / "separability.json", result)

    # -- latent space -------------------------------------------------------------------------
    proj, axes = _project(lat)
    pairs = [(0, 1)] if proj.shape[-1] == 2 else [(0, 1), (0, 2), (1, 2)] if proj.shape[-1] >= 3 else [(0, 0)]
    fig, axs = plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 4.2), squeeze=False)
    for ax, (a, b) in zip(axs[0], pairs):
        show = np.random.default_rng(seed).permutation(M)[:1500]
        for n, name in enumerate(ens.names):
            ax.scatter(proj[show, n, a], proj[show, n, b], s=3, alpha=0.35, color=COLORS[n % len(COLORS)], label=name,
                       rasterized=True)
        ax.set_xlabel(axes[a])
        ax.set_ylabel(axes[b])
        if d <= 3:
            ax.set_xlim(-1, 1)
            ax.set_ylim(-1, 1)
        ax.set_aspect("equal")
    axs[0][0].legend(markerscale=4, fontsize=8, loc="best")
    fig.suptitle(f"expert latents on held-out observations ({min(M, 1500)} of {M} shown; logistic accuracy "
                 f"{same_obs['logistic_accuracy']:.2f}, chance {same_obs['chance']:.2f})", fontsize=10)
    fig.tight_layout()
    with atomic_path(out / "latent_space.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)

    # -- decoded intentions on the bird's-eye view ---------------------------------------------
    rng = np.random.default_rng(seed)
    moving = np.nonzero(speed > 2.0)[0]
    pick = rng.choice(moving if len(moving) >= n_bev else np.arange(M), size=min(n_bev, M), replace=False)
    cols = min(3, len(pick))
    rows = -(-len(pick) // cols)
    fig, axs = plt.subplots(rows, cols, figsize=(3.6 * cols, 4.3 * rows), squeeze=False)
    with torch.no_grad():
        for ax, i in zip(axs.flat, pick):
            ax.imshow(bev_rgb(obs[i]), interpolation="nearest")
            v0 = torch.full((N,), float(speed[i]))
            _, states = dec.decode(torch.from_numpy(lat[i]).float(), v0)
            for n in range(N):
                r, c = ego_to_pixel(np.concatenate([[[0.0, 0.0]], states[n, :, :2].numpy()]))
                ax.plot(c, r, "-o", ms=3, lw=2.0, alpha=0.85, color=COLORS[n % len(COLORS)], label=ens.names[n])
            true = rollout_np(initial_state(np.float64(speed[i])), acts[i].astype(np.float64))
            r, c = ego_to_pixel(np.concatenate([[[0.0, 0.0]], true[:, :2]]))
            ax.plot(c, r, "--", lw=1.2, color="white", label=f"{demo[i]} (actual)")
            ax.set_title(f"{episode[i]} t={int(steps[i])}  v={speed[i] * 3.6:.0f} km/h\ndemonstrator {demo[i]}", fontsize=7)
            ax.set_xlim(42 - 16, 42 + 16)  # zoom: 23 m across, 17 m ahead
            ax.set_ylim(42 + 8, 42 - 24)
            ax.set_xticks([])
            ax.set_yticks([])
        for ax in list(axs.flat)[len(pick):]:
            ax.axis("off")
    axs[0][0].legend(fontsize=6, loc="lower left")
    fig.suptitle("decoded expert intentions (1 s, dots every 0.1 s) and the demonstrator's actual actions (dashed);\n"
                 "ego at (42, 42) facing up, 1.4 px/m (white squares: ego history)", fontsize=8)
    fig.tight_layout()
    with atomic_path(out / "bev_intentions.png") as tmp:
        fig.savefig(tmp, dpi=130, format="png")
    plt.close(fig)
    result["figures"] = [str(out / "latent_space.png"), str(out / "bev_intentions.png")]
    return {"encoders": ", ".join(ens.names), "windows": int(M),
            "same_obs_logistic_accuracy": same_obs["logistic_accuracy"],
            "same_obs_centroid_accuracy": same_obs["nearest_centroid_accuracy"],
            "own_data_logistic_accuracy": own["logistic_accuracy"] if own else None,
            "own_data_centroid_accuracy": own["nearest_centroid_accuracy"] if own else None,
            "true_actions_logistic_accuracy": true_int["logistic_accuracy"],
            "own_data_segment_logistic_accuracy": seg_own["logistic_accuracy"] if seg_own else None,
            "true_actions_segment_logistic_accuracy": seg_true["logistic_accuracy"] if seg_true else None,
            "true_actions_centroid_accuracy": true_int["nearest_centroid_accuracy"],
            "chance": same_obs["chance"], "out": str(out), "detail": result}
