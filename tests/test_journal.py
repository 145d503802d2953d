"""The JSON-lines journal that `generate` and `rollout` resume from (`simbench.journal`)."""

from __future__ import annotations

import json

import pytest

from simbench.errors import ConfigError, DataError
from simbench.journal import JsonlJournal


def _entry(value):
    if not isinstance(value["n"], int):
        raise TypeError("n")
    return value["n"]


def test_appended_entries_come_back_in_order(tmp_path):
    journal = JsonlJournal.create(tmp_path / "j.jsonl", {"seed": 1})
    for n in (3, 1, 2):
        journal.append({"n": n})
    fingerprint, entries = JsonlJournal(journal.path).read(_entry, "test journal")
    assert fingerprint == {"seed": 1} and entries == [3, 1, 2]
    lines = journal.path.read_bytes().splitlines()
    assert json.loads(lines[0]) == {"fingerprint": {"seed": 1}} and len(lines) == 4


def test_torn_and_damaged_lines_are_dropped_and_the_file_rewritten(tmp_path):
    journal = JsonlJournal.create(tmp_path / "j.jsonl", {"seed": 1})
    journal.append({"n": 1})
    with open(journal.path, "ab") as f:
        f.write(b'{"n": "two"}\n')  # parses, but `_entry` refuses it
        f.write(b"not json\n")
        f.write(b'{"n": 4}')  # valid JSON without its newline: torn all the same
    _, entries = journal.read(_entry, "test journal")
    assert entries == [1]
    assert journal.path.read_bytes() == b'{"fingerprint":{"seed":1}}\n{"n":1}\n'
    journal.append({"n": 5})  # starts on a line of its own
    assert journal.read(_entry, "test journal")[1] == [1, 5]


@pytest.mark.parametrize("first_line", [b"", b"[1, 2]\n", b'{"other": 1}\n', b"{\n"])
def test_a_journal_without_a_fingerprint_is_an_error_of_the_callers_class(tmp_path, first_line):
    path = tmp_path / "j.jsonl"
    path.write_bytes(first_line + b'{"n": 1}\n')
    with pytest.raises(DataError, match=f"unreadable test journal {path}"):
        JsonlJournal(path).read(_entry, "test journal")
    with pytest.raises(ConfigError, match="delete it to start over"):
        JsonlJournal(path).read(_entry, "test journal", ConfigError)
