"""The exceptions a user of fusion-adapter sees: one base class, ``fa.FusionAdapterError``.

Every error that a user's input or files cause (a bad recipe, a checkpoint that does not fit, a
missing dataset, an unknown registry name) is a :class:`FusionAdapterError` whose message says what
is wrong and how to fix it. The base is a ``ValueError`` so that ``except ValueError`` keeps working;
the subclasses below are also the built-in exception a caller would test for (``FileNotFoundError``,
``KeyError``, ...), so either ``except`` catches them. The command line prints these as
``error: <message>`` without a traceback.
"""

from __future__ import annotations


class FusionAdapterError(ValueError):
    """A user-facing error: its message names the problem and the fix."""


class MissingFileError(FusionAdapterError, FileNotFoundError):
    """A file or folder the user named does not exist."""


class ExistingRunError(FusionAdapterError, FileExistsError):
    """An output folder already holds a run that would be overwritten."""


class UnknownNameError(FusionAdapterError, KeyError):
    """A name that is not there: a registry entry, a dataset sequence, a layer, a key of a mapping."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class StateError(FusionAdapterError, RuntimeError):
    """An object is used in a state that does not allow it (detached, uninitialised, already attached)."""


class OptionError(FusionAdapterError, TypeError):
    """An option (keyword argument) a builder or a call does not take, or a value of the wrong type."""


class ContractError(FusionAdapterError, RuntimeError):
    """A user's module or data does not do what it declares (a side branch's outputs, a hook point's inputs)."""


__all__ = [
    "ContractError",
    "ExistingRunError",
    "FusionAdapterError",
    "MissingFileError",
    "OptionError",
    "StateError",
    "UnknownNameError",
]
