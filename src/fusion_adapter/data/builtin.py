"""The built-in dataset kinds: the registry imports this module on first use; the readers register their kinds
when imported (``readers``: totb, lasot, got10k, folder, video; ``multimodal``: depthtrack, vot-rgbd, lasher,
rgbt234)."""

from . import multimodal, readers  # noqa: F401
