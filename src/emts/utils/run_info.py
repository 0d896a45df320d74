"""What every run records next to its outputs: config, seed, package versions, git commit."""

from __future__ import annotations

import dataclasses
import platform
import subprocess
import sys
import time
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from emts.utils.io import atomic_write_json

_PACKAGES = ("emts", "metadrive-simulator", "torch", "numpy", "gymnasium", "numba", "safetensors")


def package_versions() -> dict[str, str]:
    out = {}
    for name in _PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
        return (sha or "unknown") + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_info(config: Any = None, seed: int | None = None, **extra: Any) -> dict[str, Any]:
    cfg = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    return {
        "config": cfg,
        "seed": seed,
        "packages": package_versions(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "git_commit": git_commit(),
        "argv": sys.argv,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **extra,
    }


def write_run_info(out_dir: str | Path, config: Any = None, seed: int | None = None, **extra: Any) -> Path:
    path = Path(out_dir) / "run_info.json"
    atomic_write_json(path, run_info(config, seed, **extra))
    return path
