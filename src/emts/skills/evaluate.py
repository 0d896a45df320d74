"""Evaluation of a skill model: reconstruction, coverage, simulator check, decode benchmark."""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from emts.skills.train import reconstruction_errors  # noqa: F401  (re-exported)

#: Family groups whose reachability is required (keep lane, change lane, brake, turn).
REQUIRED_BEHAVIOURS = {
    "keep_lane": ("cruise",),
    "change_lane": ("lane_change_left", "lane_change_right"),
    "brake": ("brake", "stop"),
    "turn": ("turn_left", "turn_right"),
}


def latent_samples(d: int, n: int, seed: int = 0):
    """``[n, d]`` scrambled Sobol points over [-1, 1]^d (even coverage of the search box)."""
    import torch

    eng = torch.quasirandom.SobolEngine(d, scramble=True, seed=seed)
    return eng.draw(n) * 2.0 - 1.0


def coverage(model, lib, n_latents: int = 2048, tolerances=(0.1, 0.25, 0.5), max_trajectories: int = 1000,
             seed: int = 0, refine_steps: int = 0, chunk: int = 64) -> dict[str, Any]:
    """Share of library trajectories the decoder can produce without the encoder: for each of
    (up to ``max_trajectories``) trajectories, decode ``n_latents`` Sobol latents at its v0 and
    take the smallest ADE [m] (optionally refined by ``refine_steps`` of gradient descent on z).
    Returns the share within each tolerance, overall and per family."""
    import torch

    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(lib), size=min(max_trajectories, len(lib)), replace=False))
    sub = lib.subset(idx)
    S = torch.as_tensor(sub.states[..., :2], dtype=torch.float32)
    V = torch.as_tensor(sub.v0, dtype=torch.float32)
    Z = latent_samples(model.cfg.latent_dim, n_latents, seed)
    dec = model.decoder
    best = np.empty(len(sub))
    with torch.no_grad():
        for lo in range(0, len(sub), chunk):
            s, v = S[lo:lo + chunk], V[lo:lo + chunk]
            B = len(v)
            _, st = dec.decode(Z.repeat(B, 1), v.repeat_interleave(n_latents))
            d = (st[..., :2].view(B, n_latents, -1, 2) - s[:, None]).norm(dim=-1).mean(-1)  # [B, K]
            ade, arg = d.min(1)
            if refine_steps:
                z = Z[arg].clone()
                with torch.enable_grad():
                    z.requires_grad_(True)
                    opt = torch.optim.Adam([z], lr=0.02)
                    for _ in range(refine_steps):
                        opt.zero_grad()
                        _, st2 = dec.decode(z, v)
                        loss = (st2[..., :2] - s).pow(2).sum(-1).add(1e-9).sqrt().mean(-1)
                        loss.sum().backward()
                        opt.step()
                        with torch.no_grad():
                            z.clamp_(-1, 1)
                _, st2 = dec.decode(z.detach(), v)
                ade = torch.minimum(ade, (st2[..., :2] - s).norm(dim=-1).mean(-1))
            best[lo:lo + B] = ade.numpy()
    fam = sub.family

    def shares(m):
        return {f"ade<={t}": float((best[m] <= t).mean()) for t in tolerances} | {"median_best_ade_m": float(np.median(best[m]))}

    out = {"n_trajectories": int(len(sub)), "n_latents": int(n_latents), "refine_steps": int(refine_steps),
           "overall": shares(np.ones(len(sub), bool)), "families": {}}
    for i, name in enumerate(lib.family_names):
        m = fam == i
        if m.any():
            out["families"][name] = shares(m) | {"n": int(m.sum())}
    return out


def reachable_behaviours(cov: dict[str, Any], tol: float = 0.25, min_share: float = 0.5) -> dict[str, bool]:
    """Each required behaviour group is reachable when, in every family of the group, at least
    ``min_share`` of the trajectories have a decoded trajectory within ``tol`` m ADE."""
    key = f"ade<={tol}"
    out = {}
    for group, fams in REQUIRED_BEHAVIOURS.items():
        present = [f for f in fams if f in cov["families"]]
        out[group] = bool(present) and all(cov["families"][f][key] >= min_share for f in present)
    return out


def sim_check(model, lib=None, n: int = 200, v0_range=(10.0, 22.0), seed: int = 0, pin_dynamics: bool = False,
              progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Decode latents, execute the actions open loop in MetaDrive from the same initial speed
    (straight, zero yaw rate) and compare MetaDrive's path with the decoder's predicted states.

    Two sets of ``n`` skills at highway speeds ``v0_range``: (a) uniform random z in the box,
    (b) encoder means of library trajectories (if ``lib``) with v0 in range, per family."""
    import torch

    from emts.motion.metadrive_rollout import PINNED_DEFAULT_DYNAMICS, MetaDriveRollouts

    rng = np.random.default_rng(seed)
    d = model.cfg.latent_dim
    sets = {}
    z = torch.as_tensor(rng.uniform(-1, 1, (n, d)), dtype=torch.float32)
    v0 = torch.as_tensor(rng.uniform(*v0_range, n), dtype=torch.float32)
    sets["random_z"] = (z, v0, None)
    if lib is not None:
        cand = np.flatnonzero((lib.v0 >= v0_range[0]) & (lib.v0 <= v0_range[1]))
        pick = np.sort(rng.choice(cand, size=min(n, len(cand)), replace=False))
        sub = lib.subset(pick)
        with torch.no_grad():
            zl = model.encode(torch.as_tensor(sub.actions), torch.as_tensor(sub.states), torch.as_tensor(sub.v0))
        sets["library_z"] = (zl, torch.as_tensor(sub.v0), sub.family)
    out: dict[str, Any] = {"v0_range": list(v0_range), "pinned_dynamics": bool(pin_dynamics)}
    with MetaDriveRollouts(seed=10_000 + seed, pin_dynamics=PINNED_DEFAULT_DYNAMICS if pin_dynamics else None) as sim:
        for name, (zz, vv, fam) in sets.items():
            with torch.no_grad():
                acts, states = model.decoder.decode(zz, vv)
            acts, states = acts.numpy(), states.numpy()
            fde, ade = np.empty(len(vv)), np.empty(len(vv))
            valid = np.ones(len(vv), bool)
            for i in range(len(vv)):
                if i and i % 25 == 0:
                    sim.next_scenario()
                tr = sim.run(float(vv[i]), acts[i])
                err = np.linalg.norm(tr.states[1:, :2] - states[i, :, :2], axis=-1)
                fde[i], ade[i], valid[i] = err[-1], err.mean(), tr.valid
                if progress:
                    progress(1)
            res = {"n": int(valid.sum()), "fde_m": float(fde[valid].mean()), "fde_p90_m": float(np.quantile(fde[valid], 0.9)),
                   "ade_m": float(ade[valid].mean()), "share_fde<=0.5": float((fde[valid] <= 0.5).mean())}
            if fam is not None:
                res["families"] = {lib.family_names[f]: {"n": int(((fam == f) & valid).sum()),
                                                         "fde_m": float(fde[(fam == f) & valid].mean())}
                                   for f in np.unique(fam) if ((fam == f) & valid).any()}
            out[name] = res
    return out


def bench_decode(model_or_decoder, n: int = 1000, repeats: int = 20, threads: int = 1) -> dict[str, Any]:
    """Time ``decode`` of ``n`` latents to actions + states (median over ``repeats``)."""
    import torch

    from emts.utils.torchsetup import setup_torch
    setup_torch(threads)
    dec = getattr(model_or_decoder, "decoder", model_or_decoder)
    z = latent_samples(dec.latent_dim, n)
    v0 = torch.linspace(0.0, 22.0, n)
    times = []
    with torch.no_grad():
        dec.decode(z, v0)
        for _ in range(repeats):
            t = time.perf_counter()
            dec.decode(z, v0)
            times.append(time.perf_counter() - t)
        t = time.perf_counter()
        dec.actions(z, v0)
        actions_only = time.perf_counter() - t
    return {"n_latents": n, "threads": threads, "decode_ms_median": 1000 * float(np.median(times)),
            "decode_ms_min": 1000 * float(np.min(times)), "actions_only_ms": 1000 * actions_only,
            "per_latent_us": 1e6 * float(np.median(times)) / n}
