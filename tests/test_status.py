"""The per-frame outcome codes: every code of every status enum has a message, the codes are
the integers stored in result arrays, and arrays of codes (NumPy, JAX, read-only) map to
messages of the same shape."""

import numpy as np
import pytest
from _arrays import KINDS, as_kind

from diffpose.estimate import Status, status_messages
from diffpose.images import TrackStatus


@pytest.mark.parametrize("enum_cls", [Status, TrackStatus])
def test_every_code_has_a_distinct_message(enum_cls):
    messages = [member.message for member in enum_cls]
    assert all(isinstance(m, str) and len(m) > 1 for m in messages)
    assert len(set(messages)) == len(messages)
    # codes are contiguous from 0, so integer arrays index them without gaps
    assert [int(m) for m in enum_cls] == list(range(len(enum_cls)))


@pytest.mark.parametrize("kind", KINDS)
def test_messages_of_a_code_array(kind):
    codes = np.array([[0, 5], [7, 1]], dtype=np.int32)
    out = status_messages(as_kind(codes, kind))
    assert out.shape == (2, 2) and out.dtype == object
    assert out[0, 1] == Status.HIGH_RESIDUAL.message
    assert out[1, 0] == Status.INTERPOLATED.message
    track = TrackStatus.messages(as_kind(codes[0], kind))
    assert list(track) == [TrackStatus.TRACKED.message,
                           TrackStatus.EXCESSIVE_MOTION.message]


def test_unknown_code_is_an_error():
    with pytest.raises(ValueError):
        status_messages(np.array([99]))
    assert not TrackStatus.HIGH_RESIDUAL.tracked and TrackStatus.REDETECTED.tracked
