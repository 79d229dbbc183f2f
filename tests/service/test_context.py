"""The one rule for the bone-ratio state a stream or a refine job starts from (``context.starting_state``)."""

from __future__ import annotations

import pytest

from physiopose.engine.bones import BoneRatioState
from physiopose.engine.skeleton import BONE_TYPES, INITIAL_RATIOS
from physiopose.service.context import starting_state
from physiopose.service.db import Storage
from physiopose.service.migrate import upgrade
from physiopose.service.models import BoneRatios


def _state(shift: float, n: int) -> dict:
    """A human state: the initial ratios with ``shift`` moved from the humerus to the ulna (the fixed ratios still
    sum to 1, as the service requires since issue 22)."""
    ratios = dict(INITIAL_RATIOS)
    ratios["ulna"] += shift
    ratios["humerus"] -= shift
    return {
        "ratios": ratios,
        "std": {t: 0.002 for t in BONE_TYPES},
        "n_updates": {t: n for t in BONE_TYPES},
    }


@pytest.fixture
def storage(tmp_path):
    url = f"sqlite:///{tmp_path / 'ctx.sqlite3'}"
    upgrade(url)
    s = Storage(url)
    yield s
    s.close()


def test_stored_state_given_ratios_reset_and_no_participant(storage):
    tenant = storage.get_or_create_tenant("t")
    storage.put_participant(tenant, "anna", _state(0.001, 40), frames_total=40)

    resumed = starting_state(storage, tenant, "anna", None, reset=False)
    assert resumed.resumed and resumed.base_frames == 40
    assert resumed.state_dict() == _state(0.001, 40)  # exactly as stored
    assert resumed.state is not None and resumed.state.n_updates.tolist() == [40] * len(BONE_TYPES)

    given = BoneRatios.model_validate(_state(0.002, 3))
    explicit = starting_state(storage, tenant, "anna", given, reset=False)  # given ratios win over the stored ones
    assert not explicit.resumed and explicit.base_frames == 0 and explicit.record is not None
    assert explicit.state_dict() == BoneRatioState.from_dict(_state(0.002, 3)).to_dict()

    reset = starting_state(storage, tenant, "anna", None, reset=True)
    assert not reset.resumed and reset.state is None and reset.state_dict() is None and reset.base_frames == 0

    unknown = starting_state(storage, tenant, "bob", None, reset=False)
    assert unknown.record is None and not unknown.resumed and unknown.state is None

    other_tenant = storage.get_or_create_tenant("u")
    assert starting_state(storage, other_tenant, "anna", None, reset=False).record is None

    anonymous = starting_state(storage, tenant, None, None, reset=False)
    assert anonymous.record is None and anonymous.state is None and anonymous.base_frames == 0


def test_invalid_given_ratios_raise_value_error(storage):
    tenant = storage.get_or_create_tenant("t")
    bad = _state(0.001, 1)
    del bad["ratios"]["ulna"]
    model = BoneRatios.model_construct(**bad)  # past the model's own checks: the state itself refuses it
    with pytest.raises(ValueError, match="missing.*ulna"):
        starting_state(storage, tenant, "anna", model, reset=False)
