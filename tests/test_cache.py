"""Stage keys: what enters them decides what a cache hit means."""
from __future__ import annotations

from dataclasses import dataclass, field

from sqil_exp.cache import KEYED_IF_SET, NOT_KEYED, stage_key


@dataclass
class Before:
    steps: int = 10


@dataclass
class After:
    steps: int = 10
    group_size: int = field(default=128, metadata=KEYED_IF_SET)   # added later
    videos: int = field(default=0, metadata=NOT_KEYED)             # cannot change a result


def test_a_field_added_later_keeps_old_keys_until_it_is_set():
    assert stage_key("quantize", After()) == stage_key("quantize", Before())
    assert stage_key("quantize", After(group_size=64)) != stage_key("quantize", Before())


def test_a_setting_that_cannot_change_results_never_enters_the_key():
    assert stage_key("evaluate", After(videos=3)) == stage_key("evaluate", After())


def test_any_keyed_value_or_input_changes_the_key():
    assert stage_key("fp", Before(11)) != stage_key("fp", Before())
    assert stage_key("fp", Before(), ("abc",)) != stage_key("fp", Before(), ("abd",))
