"""Bone-ratio state files (the engine's ``BoneRatioState.to_dict()``, optionally keyed by participant)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass

from physiopose.io._common import (
    FORMAT_VERSION,
    PathLike,
    load_json,
    require_file,
    write_text_atomic,
)

# ----------------------------------------------------------------------------------------------------------
# bone-ratio state
# ----------------------------------------------------------------------------------------------------------

BONE_RATIOS_FORMAT = "physiopose.bone_ratios"


def _read_bone_doc(p: Path) -> dict[str, Any]:
    doc = load_json(p, "bone-ratio")
    if not isinstance(doc, dict) or doc.get("format") != BONE_RATIOS_FORMAT:
        raise ValueError(f'{p}: not a bone-ratio file (expected a JSON object with "format": "{BONE_RATIOS_FORMAT}")')
    if "participants" in doc and not isinstance(doc["participants"], dict):
        raise ValueError(f"{p}: 'participants' must be an object mapping participant id to state")
    if "state" in doc and not isinstance(doc["state"], dict):
        raise ValueError(f"{p}: 'state' must be an object")
    return doc


def write_bone_ratios(path: PathLike, state_dict: Mapping[str, Any], participant: str | None = None) -> Path:
    """Persist a bone-ratio state dict (``BoneRatioState.to_dict()``) as JSON.

    Without ``participant`` the file's default ``"state"`` is (re)written; with one, the state is stored under
    ``"participants"[participant]`` and the other participants already in the file are kept. The write is
    atomic (temporary file + rename).

    Args:
        path: the ``.json`` file (created if missing).
        state_dict: a JSON-serialisable mapping (finite numbers only).
        participant: participant id (non-empty string).

    Returns:
        The path written.
    """
    p = Path(path)
    if not isinstance(state_dict, Mapping):
        raise ValueError(f"state_dict must be a mapping (BoneRatioState.to_dict()), got {type(state_dict).__name__}")
    if participant is not None and (not isinstance(participant, str) or not participant):
        raise ValueError(f"participant must be a non-empty string, got {participant!r}")
    try:
        state = json.loads(json.dumps(dict(state_dict), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"state_dict is not JSON-serialisable with finite numbers: {exc}") from None
    doc: dict[str, Any] = _read_bone_doc(p) if p.exists() else {"format": BONE_RATIOS_FORMAT}
    doc["version"] = FORMAT_VERSION
    if participant is None:
        doc["state"] = state
    else:
        doc.setdefault("participants", {})[participant] = state
    write_text_atomic(p, json.dumps(doc, indent=2, sort_keys=False, allow_nan=False) + "\n")
    return p


def read_bone_ratios(path: PathLike, participant: str | None = None) -> dict[str, Any]:
    """Read a bone-ratio state dict written by :func:`write_bone_ratios` (feed it to ``BoneRatioState.from_dict``).

    Args:
        path: the ``.json`` file.
        participant: which participant's state; ``None`` for the file's default state.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a bone-ratio file, or the requested state is absent (the message lists participants).
    """
    p = require_file(path, "bone-ratio")
    doc = _read_bone_doc(p)
    people = doc.get("participants", {})
    if participant is None:
        if "state" not in doc:
            raise ValueError(f"{p}: no default bone-ratio state; participants: {sorted(people) or 'none'}")
        return dict(doc["state"])
    if participant not in people:
        raise ValueError(
            f"{p}: no bone-ratio state for participant {participant!r}; participants: {sorted(people) or 'none'}"
        )
    return dict(people[participant])


def list_participants(path: PathLike) -> list[str]:
    """Participant ids stored in a bone-ratio file, sorted."""
    p = require_file(path, "bone-ratio")
    return sorted(_read_bone_doc(p).get("participants", {}))
