"""Typed errors carry the offending value and survive a trip through a worker process (pickle)."""

from __future__ import annotations

import pickle

import pytest

from shield_data.errors import ConfigError, DatasetError, LogExistsError, PolicyError, UnknownTaskError


@pytest.mark.parametrize("err", [ConfigError("epsilon", (1, 2), "needs 4 bounds"), UnknownTaskError("x", ["a", "b"]),
                                 LogExistsError("/tmp/a.mcap"), DatasetError("/d", "no info.json"),
                                 PolicyError("run", "missing")])
def test_errors_pickle_with_their_message_and_fields(err) -> None:
    again = pickle.loads(pickle.dumps(err))
    assert type(again) is type(err) and str(again) == str(err) and again.__dict__ == err.__dict__


def test_config_error_names_field_and_value() -> None:
    err = ConfigError("options.action_scale", 2.0, "must be in (0, 1]")
    assert err.field == "options.action_scale" and err.value == 2.0
    assert str(err) == "options.action_scale=2.0: must be in (0, 1]"
