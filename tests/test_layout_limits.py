"""The sizes issue 43 set for what a newcomer reads first: a README of at most 300 lines and a ``uambrl_sac.py``
that holds the Dyna loop in under 500 (the rest lives in its own modules); a formatter run can break either."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_readme_has_at_most_300_lines():
    assert len((REPO / "README.md").read_text().splitlines()) <= 300


def test_the_algorithm_file_stays_under_500_lines():
    assert len((REPO / "sb3_uambrl" / "uambrl" / "uambrl_sac.py").read_text().splitlines()) < 500
