"""The product's text stays readable and speaks of the product: the README and the docs stay short,
and no tracked file or file name speaks of how its authors organised their work (name dates,
commits and hosts instead)."""
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BINARY_SUFFIXES = {".pt", ".npz", ".png", ".msgpack", ".jsonl", ".npy", ".gz", ".zip", ".pdf", ".jpg"}

# The words are built from pieces so that this file does not match itself.
_ORDINALS = ("first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth"
             "|thirteenth|[a-z]+teenth|twentieth|twenty-\\w+")
_SIT = "sit" + "ting"
_SESSION = "sess" + "ion"
PROCESS_WORDS = re.compile(
    "|".join([
        rf"\b{_SIT}s?\b",
        rf"\b({_ORDINALS})\s+({_SESSION}|{_SIT}|period)\b",
        rf"\b(this|previous|earlier)\s+{_SESSION}\b",
        r"\bother\s+" + "engin" + r"eers\b",
        r"kept\s+beside\s+this\s+" + "repo" + "sitory",
        r"\b" + "DES" + r"IGN\.md\b",
    ]),
    re.IGNORECASE,
)
# A path component that numbers a work period ("s21-...") or names one.
PROCESS_NAMES = re.compile(rf"(^|/)s\d+-|{_SIT}", re.IGNORECASE)


def tracked_files() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [name for name in out.stdout.decode().split("\0") if name]


def is_text(name: str) -> bool:
    path = Path(name)
    if path.suffix in BINARY_SUFFIXES:
        return False
    return not (name.startswith("results/") and path.suffix == ".json")  # result data


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (at most 150)"
    long = [i + 1 for i, line in enumerate(lines) if len(line) > 250]
    assert not long, f"README.md lines longer than 250 characters: {long}"


def test_docs_are_short():
    long = {p.name: n for p in sorted((ROOT / "docs").glob("*.md"))
            if (n := len(p.read_text().splitlines())) > 250}
    assert not long, f"docs longer than 250 lines: {long}"


def test_no_work_period_words_in_tracked_files():
    found = []
    for name in tracked_files():
        path = ROOT / name
        if not is_text(name) or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if match := PROCESS_WORDS.search(line):
                found.append(f"{name}:{number}: {match.group(0)!r}")
    assert not found, "process words in tracked files:\n" + "\n".join(found)


def test_no_work_period_file_names():
    bad = [name for name in tracked_files() if PROCESS_NAMES.search(name)]
    assert not bad, f"file names that number or name a work period: {bad}"
