"""Run MetaDrive without network access.

MetaDrive 0.4.3 downloads an assets archive (3-D models, textures) when its engine starts,
whether or not anything is rendered. Physics-only ("headless") mode with the top-down
observation reads none of those files, so when the assets are absent we skip the download
for headless engines (a runtime patch of ``BaseEngine.try_pull_asset``; nothing in
site-packages is edited). Asking for 3-D rendering without assets raises
:class:`~emts.errors.SimulatorError` with instructions instead of a network traceback.
"""

from __future__ import annotations

import os
from pathlib import Path

from emts.errors import SimulatorError

_PATCHED = False


def quiet_media_drivers() -> None:
    """pygame renders the bird's-eye view offscreen; no display and no sound card needed.

    MetaDrive's view calls ``pygame.init()``, which also opens an audio device: SDL then runs a
    real-time audio thread for the life of the process, even with the dummy driver. Nothing here
    plays sound, and a native thread started at that moment is the likeliest source of the rare
    segmentation faults seen while a view was being created, so ``pygame.init()`` leaves the mixer
    alone (an explicit ``pygame.mixer.init()`` still works).
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame.mixer

    # pygame.init() calls each module's _internal_mod_init (pygame's base.c, pg_mod_autoinit)
    pygame.mixer._internal_mod_init = _leave_the_mixer_alone


def _leave_the_mixer_alone() -> None:
    return None


def metadrive_assets_dir() -> Path:
    import metadrive

    return Path(metadrive.__file__).resolve().parent / "assets"


def metadrive_assets_present() -> bool:
    """True when the full asset pack (matching version, textures) is installed."""
    root = metadrive_assets_dir()
    version = root / "version.txt"
    texture = root / "textures" / "grass1" / "GroundGrassGreen002_COL_1K.jpg"
    if not (version.is_file() and texture.is_file()):
        return False
    from metadrive.version import VERSION

    return version.read_text().strip().splitlines()[0].strip() == VERSION


def prepare_metadrive(render_3d: bool = False) -> None:
    """Call before creating any MetaDrive env in this process.

    Headless: never touches the network. 3-D rendering: requires the asset pack.
    """
    global _PATCHED
    quiet_media_drivers()
    if metadrive_assets_present():
        return
    if render_3d:
        raise SimulatorError(
            f"3-D rendering needs MetaDrive's asset pack, which is not installed in {metadrive_assets_dir()} "
            "and cannot be downloaded offline: on a machine with internet run `python -m metadrive.pull_asset`, "
            "copy the assets folder there, or use the headless top-down observation (the default)"
        )
    if not _PATCHED:
        from metadrive.engine.base_engine import BaseEngine

        def _skip_asset_download() -> None:  # headless physics reads no asset files
            return None

        BaseEngine.try_pull_asset = staticmethod(_skip_asset_download)
        _PATCHED = True
