"""Atomic file writes and pickle-free checkpoints.

Every artifact is written to a temporary file in the destination directory and renamed into
place, so an interrupted run never leaves a half-written file. Checkpoints are a
``safetensors`` file of tensors plus a JSON metadata blob stored in the safetensors header:
loading never executes pickled code.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping

from emts.errors import UserError


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    ``suffix`` defaults to the destination's suffix (some writers, e.g. numpy's savez, append
    an extension when it is missing).
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=suffix if suffix is not None else dest.suffix + ".tmp" + dest.suffix, dir=dest.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes 0600 (and some writers recreate the file): artifacts get ordinary permissions
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, dest)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def save_checkpoint(path: str | os.PathLike, tensors: Mapping[str, Any], metadata: Mapping[str, Any]) -> None:
    """Write ``tensors`` (name -> torch.Tensor) and JSON-able ``metadata`` atomically."""
    from safetensors.torch import save_file

    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(flat, str(tmp), metadata={"emts": json.dumps(dict(metadata), default=_json_default)})


def load_checkpoint(path: str | os.PathLike, kind: str | None = None) -> tuple[dict, dict]:
    """Load ``(tensors, metadata)``; a missing, corrupt or wrong-kind file raises UserError.

    ``kind`` (if given) must equal ``metadata["kind"]``, so a VAE checkpoint is never loaded
    as an encoder by mistake.
    """
    from safetensors import safe_open

    p = Path(path)
    if not p.is_file():
        raise UserError(f"checkpoint not found: {p} (check the path, or train one first)")
    try:
        with safe_open(str(p), framework="pt") as f:
            meta_raw = (f.metadata() or {}).get("emts")
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        metadata = json.loads(meta_raw) if meta_raw else {}
    except Exception as exc:  # safetensors raises several types for corrupt headers
        raise UserError(f"checkpoint {p} is corrupt or not an emts checkpoint ({type(exc).__name__}); re-create it") from None
    if kind is not None and metadata.get("kind") != kind:
        raise UserError(f"checkpoint {p} holds a {metadata.get('kind')!r}, expected a {kind!r} checkpoint")
    return tensors, metadata
