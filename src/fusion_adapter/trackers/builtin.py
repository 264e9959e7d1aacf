"""The built-in tracker families: the registry imports this module on first use, and each family registers its
bindings when imported (atom*, dimp*, ostrack*, tomp*: see each family's ``__init__``). A new family adds itself
here, or registers through the ``fusion_adapter.trackers`` entry-point group from a package of its own."""

from . import atom, dimp, ostrack, tomp  # noqa: F401
