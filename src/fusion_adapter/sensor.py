"""The second sensor's identity: which modality an adapter's side branches read, as which channels, prepared how.

A second-sensor sequence's frames carry ``meta["aux"]`` from their reader (``modality`` "depth" or "thermal",
``channels``, ``preprocessing`` (form, clip, scaling) and ``bit_depth``); a side branch declares the modality it
reads (``aux_modality``) beside its ``aux_channels``; a trained adapter records what it was trained on
(adapter.json's ``sensor``). The trainer, the runner (``track``, ``eval``'s inputs) and the TraX server compare
what they are given with what is expected through :func:`check_sensor`, which names both sides and the fix, so
that a depth adapter never tracks on infrared, nor a grey-depth adapter on JET maps, without a word. Where a user
means it, the override is explicit (``allow_sensor_mismatch``, ``--allow-sensor-mismatch``). The channel count
stays the second line of defence.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .errors import FusionAdapterError

#: The parts of a sensor record that must agree (a record may leave out what it does not know).
SENSOR_KEYS: tuple[str, ...] = ("modality", "channels", "preprocessing", "bit_depth")

__all__ = [
    "SENSOR_KEYS",
    "SensorMismatchError",
    "check_sensor",
    "describe_sensor",
    "preparation",
    "sensor_mismatch",
    "sensor_record",
]


class SensorMismatchError(FusionAdapterError):
    """Frames of another sensor, or prepared otherwise, than the side branches (or the adapter) were made for."""


def sensor_record(aux: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The sensor identity in a sequence's ``meta["aux"]`` (or an adapter's record): the :data:`SENSOR_KEYS` it
    holds, None for RGB only."""
    if not aux:
        return None
    return {key: aux[key] for key in SENSOR_KEYS if aux.get(key) is not None}


def describe_sensor(record: Mapping[str, Any] | None) -> str:
    """One phrase for messages: ``depth, 1 channel, prepared {form: gray, ...}, 16-bit`` (``RGB only`` for None)."""
    if not record:
        return "RGB only"
    parts = [str(record.get("modality", "an unnamed modality"))]
    if "channels" in record:
        parts.append(f"{record['channels']} channel{'s' if record['channels'] != 1 else ''}")
    if record.get("preprocessing"):
        parts.append(f"prepared {record['preprocessing']}")
    if record.get("bit_depth"):
        parts.append(f"{record['bit_depth']}-bit")
    return ", ".join(parts)


def sensor_mismatch(expected: Mapping[str, Any] | None, found: Mapping[str, Any] | None) -> str | None:
    """What differs between the sensor ``expected`` and the one ``found`` (None when they agree).

    Only what ``expected`` states is compared (a branch knows its modality and channels, a trained adapter also
    its preparation); None on either side means RGB only, which never matches a second sensor.
    """
    if not expected and not found:
        return None
    if not expected or not found:
        return f"{describe_sensor(found)} where {describe_sensor(expected)} is expected"
    differing = [key for key in SENSOR_KEYS if key in expected and key in found and expected[key] != found[key]]
    differing += [key for key in ("modality",) if key in expected and key not in found]
    if not differing:
        return None
    return "; ".join(f"{key} {found.get(key)!r} where {expected[key]!r} is expected" for key in differing)


def check_sensor(expected: Mapping[str, Any] | None, found: Mapping[str, Any] | None, where: str, fix: str) -> None:
    """Raise :class:`SensorMismatchError` when ``found`` is not the sensor ``expected``; ``where`` names what was
    given (a sequence, a TraX session, a dataset) and ``fix`` what to do."""
    difference = sensor_mismatch(expected, found)
    if difference is not None:
        raise SensorMismatchError(
            f"{where}: {difference} (given: {describe_sensor(found)}; expected: {describe_sensor(expected)}); {fix}"
        )


def preparation(expected: Mapping[str, Any] | None, modality: str, form: str | None) -> dict[str, Any]:
    """How to prepare ``modality`` frames for a tracker that expects the sensor ``expected``: the preparation it
    records (an adapter's clip, range, form, ...) when it reads that modality, with ``form`` (a command's
    ``--depth-form`` / ``--infrared-form``) in place of the recorded form when given; ``{}`` leaves the readers'
    defaults."""
    recorded = dict((expected or {}).get("preprocessing") or {}) if (expected or {}).get("modality") == modality else {}
    return {**recorded, "form": form} if form is not None else recorded
