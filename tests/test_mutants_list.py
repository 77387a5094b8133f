"""tests/mutants.toml stays applicable: each mutant's snippet occurs exactly once in its file (a snippet that a
later change removed or duplicated makes `tests/mutants.py` report the mutant stale, not killed), its test files
and test functions exist, and names are unique."""

from pathlib import Path

import mutants

ROOT = Path(__file__).resolve().parents[1]


def test_every_mutant_applies_once_and_names_existing_tests():
    listed = mutants.load()
    assert len(listed) > 100
    stale = [m["name"] for m in listed if (ROOT / m["file"]).read_text().count(m["find"]) != 1]
    assert stale == []
    assert all(m["find"] != m["replace"] for m in listed)
    for m in listed:
        for t in m["tests"]:                              # a file, or a file::test node
            file, _, test = t.partition("::")
            assert (ROOT / file).is_file(), (m["name"], t)
            assert not test or f"def {test.split('[')[0]}(" in (ROOT / file).read_text(), (m["name"], t)
    names = [m["name"] for m in listed]
    assert len(set(names)) == len(names)
