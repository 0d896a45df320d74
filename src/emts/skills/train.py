"""Training of the skill VAE on a motion-primitive library (``emts skills train``)."""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from emts.skills.config import SkillModelConfig, SkillTrainConfig  # noqa: F401  (re-exported)


def _tensors(lib):
    import torch

    return (torch.as_tensor(lib.actions, dtype=torch.float32), torch.as_tensor(lib.states, dtype=torch.float32),
            torch.as_tensor(lib.v0, dtype=torch.float32), torch.as_tensor(lib.family.astype(np.int64)))


def reconstruction_errors(model, lib, batch: int = 8192) -> dict[str, Any]:
    """Encode with the posterior mean, decode, compare: per family and overall ADE/FDE [m],
    action MSE, mean absolute action error and mean absolute speed error [m/s]."""
    import torch

    A, S, V, F = _tensors(lib)
    ade, fde, amse, amae, vmae = [], [], [], [], []
    with torch.no_grad():
        for lo in range(0, len(V), batch):
            sl = slice(lo, lo + batch)
            z = model.encode(A[sl], S[sl], V[sl])
            a_hat, s_hat = model.decoder.decode(z, V[sl])
            d = (s_hat[..., :2] - S[sl, :, :2]).norm(dim=-1)
            ade.append(d.mean(-1))
            fde.append(d[:, -1])
            amse.append((a_hat - A[sl]).pow(2).mean((-1, -2)))
            amae.append((a_hat - A[sl]).abs().mean((-1, -2)))
            vmae.append((s_hat[..., 3] - S[sl, :, 3]).abs().mean(-1))
    ade, fde, amse, amae, vmae = (torch.cat(x).numpy() for x in (ade, fde, amse, amae, vmae))
    fam = F.numpy()

    def summary(m):
        return {"n": int(m.sum()), "ade_m": float(ade[m].mean()), "fde_m": float(fde[m].mean()),
                "fde_p95_m": float(np.quantile(fde[m], 0.95)), "action_mse": float(amse[m].mean()),
                "action_mae": float(amae[m].mean()), "speed_mae_m_s": float(vmae[m].mean())}

    out = {"overall": summary(np.ones(len(fam), bool)), "families": {}}
    for i, name in enumerate(lib.family_names):
        m = fam == i
        if m.any():
            out["families"][name] = summary(m)
    worst = max(out["families"].items(), key=lambda kv: kv[1]["ade_m"])
    out["worst_family"] = {"name": worst[0], "ade_ratio": worst[1]["ade_m"] / max(out["overall"]["ade_m"], 1e-12),
                           "fde_ratio": worst[1]["fde_m"] / max(out["overall"]["fde_m"], 1e-12)}
    return out


def train(cfg: SkillTrainConfig, library, out_dir: str | Path | None = None, progress: bool = True,
          log: Callable[[str], None] = print):
    """Train a :class:`SkillVAE` on ``library`` (a :class:`~emts.motion.library.Library`).

    Writes (if ``out_dir``): ``skill_vae.safetensors`` (final weights), ``metrics.json``,
    ``config.json``, ``losses.csv``, TensorBoard events under ``tb/``, ``run_info.json``.
    Returns ``(model, metrics)``."""
    import torch
    from tqdm import tqdm

    from emts.errors import UserError
    from emts.skills.vae import SkillVAE, count_parameters, save_skill_model
    from emts.utils.io import atomic_write_json
    from emts.utils.run_info import write_run_info

    if library.T != cfg.model.T:
        raise UserError(f"the library has T={library.T} steps but model.T={cfg.model.T}; rebuild the library or set --model.T {library.T}")
    from emts.utils.torchsetup import setup_torch
    setup_torch(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    train_lib, test_lib = library.split(cfg.test_share, cfg.split_seed) if cfg.test_share > 0 else (library, None)
    A, S, V, F = _tensors(train_lib)
    counts = torch.bincount(F, minlength=len(library.family_names)).clamp(min=1).double()
    weights = counts[F].pow(-cfg.balance)
    n_fam = len(library.family_names)
    family_boost = torch.ones(n_fam, dtype=torch.float64)
    model = SkillVAE(cfg.model, library.params)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(V) / cfg.batch_size))
    total_steps = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / total_steps)))

    out = Path(out_dir) if out_dir else None
    writer = csv_file = csv_writer = None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        write_run_info(out, cfg, cfg.seed, library=library.meta.get("config"), n_train=len(V),
                       n_test=len(test_lib) if test_lib else 0)
        atomic_write_json(out / "config.json", dataclasses.asdict(cfg))
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tb"))
        except Exception as exc:  # tensorboard is optional at run time
            log(f"TensorBoard logging off ({type(exc).__name__}: {exc})")
        csv_file = open(out / "losses.csv", "w", newline="")
        csv_writer = csv.writer(csv_file)
        csv_writer.writerow(["epoch", "step", "loss", "action_mse", "ade_m", "speed_mae", "kl", "zeta", "lr",
                             "val_ade_m", "val_fde_m", "val_action_mse", "seconds"])
    log(f"training skill VAE ({count_parameters(model)} parameters) on {len(V)} trajectories "
        f"({len(test_lib) if test_lib else 0} held out), {cfg.epochs} epochs x {steps_per_epoch} steps")
    t0 = time.time()
    step = 0
    history = []
    bar = tqdm(range(cfg.epochs), desc="skill VAE", unit="epoch", disable=not progress, dynamic_ncols=True)
    val: dict[str, Any] = {}
    for epoch in bar:
        model.train()
        zeta = cfg.zeta * min(1.0, (epoch + 1) / cfg.kl_warmup_epochs) if cfg.kl_warmup_epochs else cfg.zeta
        w = weights * family_boost[F] if cfg.family_reweight > 0 else weights
        idx = torch.multinomial(w, len(V), replacement=True, generator=gen) if (cfg.balance > 0 or cfg.family_reweight > 0) \
            else torch.randperm(len(V), generator=gen)
        sums = {"loss": 0.0, "action_mse": 0.0, "ade_m": 0.0, "speed_mae": 0.0, "kl": 0.0}
        fam_err = torch.zeros(n_fam, dtype=torch.float64)
        fam_n = torch.zeros(n_fam, dtype=torch.float64)
        for b in range(steps_per_epoch):
            bi = idx[b * cfg.batch_size:(b + 1) * cfg.batch_size]
            loss, parts = model.loss(A[bi], S[bi], V[bi], zeta, cfg.action_weight, cfg.position_weight,
                                     cfg.speed_weight, generator=gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            step += 1
            for k in sums:
                sums[k] += float(parts[k])
            fam_err.index_add_(0, F[bi], parts["ade_per_sample"].double())
            fam_n.index_add_(0, F[bi], torch.ones(len(bi), dtype=torch.float64))
        avg = {k: v / steps_per_epoch for k, v in sums.items()}
        if cfg.family_reweight > 0:
            # Minimax over families: sample the families with the larger training error more often.
            seen = fam_n > 0
            fe = torch.where(seen, fam_err / fam_n.clamp(min=1), fam_err.new_zeros(()))
            ratio = fe / fe[seen].mean().clamp(min=1e-12)
            target = ratio.clamp(0.25, 8.0).pow(cfg.family_reweight)
            family_boost = torch.where(seen, 0.7 * family_boost + 0.3 * target, family_boost)
        if not math.isfinite(avg["loss"]):
            raise UserError(f"skill VAE training diverged at epoch {epoch + 1} (loss {avg['loss']}); lower --lr")
        row = {"epoch": epoch + 1, "step": step, **avg, "zeta": zeta, "lr": sched.get_last_lr()[0]}
        if test_lib is not None and ((epoch + 1) % cfg.eval_every == 0 or epoch + 1 == cfg.epochs):
            model.eval()
            rec = reconstruction_errors(model, test_lib)["overall"]
            val = {"val_ade_m": rec["ade_m"], "val_fde_m": rec["fde_m"], "val_action_mse": rec["action_mse"]}
            row.update(val)
        row["seconds"] = round(time.time() - t0, 2)
        history.append(row)
        bar.set_postfix(loss=f"{avg['loss']:.4f}", ade=f"{avg['ade_m']:.3f}", kl=f"{avg['kl']:.2f}",
                        **({"val_ade": f"{val['val_ade_m']:.3f}"} if val else {}))
        if csv_writer:
            csv_writer.writerow([row.get(k, "") for k in ("epoch", "step", "loss", "action_mse", "ade_m", "speed_mae", "kl", "zeta",
                                                          "lr", "val_ade_m", "val_fde_m", "val_action_mse", "seconds")])
            csv_file.flush()
        if writer:
            for k, v in row.items():
                if k not in ("epoch", "step"):
                    writer.add_scalar(f"skills/{k}", v, epoch + 1)
    bar.close()
    model.eval()
    metrics: dict[str, Any] = {"train_seconds": round(time.time() - t0, 1), "epochs": cfg.epochs,
                               "final_train": history[-1], "n_train": len(V), "parameters": count_parameters(model)}
    if test_lib is not None:
        metrics["heldout"] = reconstruction_errors(model, test_lib)
    if out:
        save_skill_model(model, out / "skill_vae.safetensors",
                         {"train": dataclasses.asdict(cfg), "library": library.meta.get("config"),
                          "family_names": list(library.family_names),
                          "heldout_overall": metrics.get("heldout", {}).get("overall")})
        atomic_write_json(out / "metrics.json", metrics)
        if csv_file:
            csv_file.close()
        if writer:
            writer.close()
    log(f"done in {metrics['train_seconds']} s" + (
        f": held-out ADE {metrics['heldout']['overall']['ade_m']:.3f} m, FDE {metrics['heldout']['overall']['fde_m']:.3f} m"
        if test_lib is not None else ""))
    return model, metrics

