"""Pictures of the library and the skill latent space (``emts skills plot``), PNG via Agg."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    from emts.utils.io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    _plt().close(fig)
    return path


def _family_colours(names):
    plt = _plt()
    cmap = plt.get_cmap("tab20")
    return {n: cmap(i % 20) for i, n in enumerate(names)}


def _family_grid(plt, n: int, cols: int = 4):
    """One panel per family, ``cols`` to a row."""
    rows = int(np.ceil(n / cols))
    return plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), constrained_layout=True)


def plot_library(lib, path: Path, per_family: int = 60, seed: int = 0) -> Path:
    """xy paths (start frame) of random trajectories of each family, coloured by v0."""
    plt = _plt()
    names = lib.family_names
    fig, axes = _family_grid(plt, len(names))
    rng = np.random.default_rng(seed)
    norm = plt.Normalize(0.0, float(lib.v0.max()))
    t = np.arange(lib.T + 1) * lib.params.dt
    cmap = plt.get_cmap("viridis")
    for i, ax in enumerate(axes.flat):
        if i >= len(names):
            ax.axis("off")
            continue
        idx = np.flatnonzero(lib.family == i)
        ax.set_title(f"{names[i]} (n={len(idx)})", fontsize=9)
        if len(idx) == 0:
            continue
        pick = rng.choice(idx, size=min(per_family, len(idx)), replace=False)
        straight = np.abs(lib.states[idx, :, 1]).max() < 1e-3  # speed-profile families: plot v(t)
        for j in pick:
            if straight:
                ax.plot(t, np.concatenate([[lib.v0[j]], lib.states[j, :, 3]]), color=cmap(norm(lib.v0[j])), lw=0.8)
            else:
                xy = np.concatenate([[[0.0, 0.0]], lib.states[j, :, :2]])
                ax.plot(xy[:, 0], xy[:, 1], color=cmap(norm(lib.v0[j])), lw=0.8, alpha=0.8)
        ax.set_xlabel("t [s]" if straight else "x [m]", fontsize=8)
        ax.set_ylabel("v [m/s] (straight)" if straight else "y [m]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, shrink=0.6, label="v0 [m/s]")
    fig.suptitle(f"Motion-primitive library: {len(lib)} trajectories of T={lib.T} steps (start frame)")
    return _save(fig, path)


def _encode(model, lib, n: int, seed: int):
    import torch

    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(lib), size=min(n, len(lib)), replace=False))
    sub = lib.subset(idx)
    with torch.no_grad():
        z = model.encode(torch.as_tensor(sub.actions), torch.as_tensor(sub.states), torch.as_tensor(sub.v0)).numpy()
    return z, sub


def plot_latent_space(model, lib, path: Path, n: int = 6000, seed: int = 0) -> Path:
    """Encoder means of library trajectories, coloured by family: pairwise panels for d <= 3,
    else the first two principal components."""
    plt = _plt()
    z, sub = _encode(model, lib, n, seed)
    d = z.shape[1]
    if d <= 3:
        pairs = [(0, 1), (0, 2), (1, 2)][: max(1, d * (d - 1) // 2)] if d > 1 else [(0, 0)]
        proj = [(z[:, a], z[:, b], f"z{a}", f"z{b}") for a, b in pairs]
    else:
        zc = z - z.mean(0)
        _, _, vt = np.linalg.svd(zc, full_matrices=False)
        p = zc @ vt[:2].T
        proj = [(p[:, 0], p[:, 1], "PC1", "PC2")]
    colours = _family_colours(lib.family_names)
    fig, axes = plt.subplots(1, len(proj), figsize=(5.2 * len(proj), 5), squeeze=False, constrained_layout=True)
    for ax, (a, b, la, lb) in zip(axes[0], proj):
        for i, name in enumerate(lib.family_names):
            m = sub.family == i
            if m.any():
                ax.scatter(a[m], b[m], s=3, color=colours[name], label=name, alpha=0.7)
        ax.set_xlabel(la)
        ax.set_ylabel(lb)
        if d <= 3:
            ax.set_xlim(-1.05, 1.05)
            ax.set_ylim(-1.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(markerscale=4, fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle(f"Skill latent space (tanh of posterior means, {len(z)} library trajectories)")
    return _save(fig, path)


def plot_traversal(model, path: Path, speeds=(5.0, 15.0), steps: int = 11) -> Path:
    """Decoded trajectories along each latent axis (others 0), from -1 to +1, at two speeds."""
    import torch

    plt = _plt()
    d = model.cfg.latent_dim
    n_axes = min(d, 4)
    fig, axes = plt.subplots(len(speeds), n_axes, figsize=(4.2 * n_axes, 3.4 * len(speeds)), squeeze=False,
                             constrained_layout=True)
    cmap = plt.get_cmap("coolwarm")
    t = torch.linspace(-1.0, 1.0, steps)
    for r, v in enumerate(speeds):
        for a in range(n_axes):
            z = torch.zeros(steps, d)
            z[:, a] = t
            with torch.no_grad():
                _, st = model.decoder.decode(z, torch.full((steps,), float(v)))
            ax = axes[r][a]
            for k in range(steps):
                xy = np.concatenate([[[0.0, 0.0]], st[k, :, :2].numpy()])
                ax.plot(xy[:, 0], xy[:, 1], color=cmap(k / (steps - 1)), lw=1.2)
            ax.set_title(f"z{a} from -1 (blue) to +1 (red), v0={v:g} m/s", fontsize=9)
            ax.set_xlabel("x [m]", fontsize=8)
            ax.set_ylabel("y [m]", fontsize=8)
            ax.grid(alpha=0.3)
    fig.suptitle("Decoded skills along lines in latent space")
    return _save(fig, path)


def plot_reconstructions(model, lib, path: Path, per_family: int = 3, seed: int = 0) -> Path:
    """Original (solid) vs reconstructed (dashed) trajectories, a few per family."""
    import torch

    plt = _plt()
    names = lib.family_names
    fig, axes = _family_grid(plt, len(names))
    rng = np.random.default_rng(seed)
    colours = plt.get_cmap("tab10")
    for i, ax in enumerate(axes.flat):
        if i >= len(names):
            ax.axis("off")
            continue
        idx = np.flatnonzero(lib.family == i)
        ax.set_title(names[i], fontsize=9)
        if len(idx) == 0:
            continue
        pick = rng.choice(idx, size=min(per_family, len(idx)), replace=False)
        sub = lib.subset(np.sort(pick))
        with torch.no_grad():
            z = model.encode(torch.as_tensor(sub.actions), torch.as_tensor(sub.states), torch.as_tensor(sub.v0))
            _, st = model.decoder.decode(z, torch.as_tensor(sub.v0))
        straight = np.abs(lib.states[idx, :, 1]).max() < 1e-3  # speed-profile families: plot v(t)
        t = np.arange(lib.T + 1) * lib.params.dt
        for k in range(len(sub)):
            if straight:
                o = np.stack([t, np.concatenate([[sub.v0[k]], sub.states[k, :, 3]])], -1)
                r = np.stack([t, np.concatenate([[sub.v0[k]], st[k, :, 3].numpy()])], -1)
            else:
                o = np.concatenate([[[0.0, 0.0]], sub.states[k, :, :2]])
                r = np.concatenate([[[0.0, 0.0]], st[k, :, :2].numpy()])
            ax.plot(o[:, 0], o[:, 1], "-", color=colours(k), lw=1.5, label=f"v0={sub.v0[k]:.1f}")
            ax.plot(r[:, 0], r[:, 1], "--", color=colours(k), lw=1.5)
        ax.set_xlabel("t [s]" if straight else "x [m]", fontsize=8)
        ax.set_ylabel("v [m/s]" if straight else "y [m]", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    fig.suptitle("Held-out library trajectories (solid) and their reconstructions (dashed)")
    return _save(fig, path)


def plot_all(model, lib, out_dir: str | Path, test_lib=None) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ev = test_lib if test_lib is not None else lib
    return [plot_library(lib, out / "library_families.png"),
            plot_latent_space(model, ev, out / "latent_space.png"),
            plot_traversal(model, out / "latent_traversal.png"),
            plot_reconstructions(model, ev, out / "reconstructions.png")]
