"""Skill latent space (TaEc): the skill VAE over the motion-primitive library.

The API the rest of emts uses (import from :mod:`emts.skills.vae`; torch is imported there):
``load_default_decoder()`` -> ``SkillDecoder`` with
``decode(z [B, d], v0 [B]) -> (actions [B, T, 2], states [B, T, 4])``, ``load_skill_model(path)``.
"""


def __getattr__(name):  # lazy, so that importing emts.skills (e.g. for the CLI) stays torch-free
    if name in ("load_default_decoder", "load_default_model", "load_skill_model", "SkillDecoder", "SkillVAE"):
        from emts.skills import vae

        return getattr(vae, name)
    raise AttributeError(f"module 'emts.skills' has no attribute {name!r}")
