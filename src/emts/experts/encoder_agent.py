"""An expert intention encoder driving on its own (closed-loop check of ``pi_theta_n``).

Each decision: ``z = pi_theta_n(o_t, v_t)`` (the density's centre), decode it with the frozen
skill decoder at the current speed, and return the T actions ``[T, 2]``; the evaluator executes
all T without re-planning (as EMTS acts) and asks again.

``emts evaluate --scenario highway --policy encoder:PATH`` (``PATH``: an encoder checkpoint, or
the name of a shipped expert such as ``expert-aggressive``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


class EncoderAgent:
    def __init__(self, ensemble, decoder, path: str = ""):
        self.ensemble = ensemble
        self.decoder = decoder
        self.name = f"encoder:{path}"

    @classmethod
    def load(cls, path: str | Path, decoder_path: str | None = None) -> "EncoderAgent":
        from emts.experts.encoder import DEFAULT_EXPERTS, decoder_sha, default_checkpoint, load_encoder, resolve_decoder

        p = Path(path)
        if not p.exists() and str(path) in DEFAULT_EXPERTS:
            p = default_checkpoint(str(path))
        from emts.utils.torchsetup import setup_torch
        setup_torch(1)
        ens = load_encoder(p)
        dec = resolve_decoder(decoder_path)
        want = ens.metadata[0].get("decoder_sha")
        if want and want != decoder_sha(dec):
            import warnings

            warnings.warn(f"encoder {p} was trained against another skill decoder ({want}); its latents may decode wrongly")
        return cls(ens, dec, str(path))

    def reset(self, env, seed: int) -> None:
        pass

    @torch.no_grad()
    def act(self, obs: np.ndarray, env) -> np.ndarray:
        speed = float(env.vehicle.speed)
        z = self.ensemble.latents(obs[None], torch.tensor([speed]))[:, 0]  # [1, d]
        actions, _ = self.decoder.decode(z, torch.tensor([speed]))
        return actions[0].numpy().astype(np.float64)
