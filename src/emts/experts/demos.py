"""Open an expert dataset in either layout: the npz one of ``emts experts collect``
(:class:`emts.experts.dataset.DemoDataset`) or a Minari copy
(:class:`emts.experts.minari_io.MinariDemos`, same interface). Its own module so that the two
layouts' modules need not import each other."""

from __future__ import annotations

from pathlib import Path

from emts.experts.dataset import MANIFEST, DemoDataset


def load_demonstrations(root: str | Path):
    """The expert dataset at ``root``; what every reader opens."""
    root = Path(root)
    if not (root / MANIFEST).is_file():
        from emts.experts.minari_io import MinariDemos, find_minari

        if find_minari(root) is not None:
            return MinariDemos.open(root)
    return DemoDataset.open(root)
