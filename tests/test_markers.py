"""Every test file that starts OS processes or reads committed results/ carries its marker, so the
everyday ``python -m pytest -q`` stays the fast code tests (markers: tests/conftest.py)."""
import re
from pathlib import Path

import pytest

from conftest import ARTEFACT_EXEMPT, ARTEFACT_TESTS, PROCESS_EXEMPT, PROCESS_FILES

TESTS = Path(__file__).resolve().parent
STARTS_PROCESSES = re.compile(
    r"\bsubprocess\b|\bPopen\b|\bmultiprocessing\b|\bos\.(fork|spawn|exec)|\bsys\.executable\b|ProcessPool"
    r"|\btest_runtime_support\b|\brun_child_steps\b|swarm_runtime(\.| import )(launcher|run_cli)\b")
READS_RESULTS = re.compile(r"""["']results["'/]""")
SOURCES = sorted(p for p in TESTS.glob("*.py") if p.name != "conftest.py")


def _files(entries) -> set[str]:
    return {entry.split("::")[0] for entry in entries}


@pytest.mark.parametrize("pattern, marked, exempt, marker", [
    (STARTS_PROCESSES, PROCESS_FILES, PROCESS_EXEMPT, "process"),
    (READS_RESULTS, ARTEFACT_TESTS, ARTEFACT_EXEMPT, "artefact"),
], ids=["process", "artefact"])
def test_every_file_that_needs_a_marker_has_it(pattern, marked, exempt, marker):
    unmarked = [p.name for p in SOURCES if p.name != Path(__file__).name and pattern.search(p.read_text())
                and p.name not in _files(marked) and p.name not in exempt]
    assert not unmarked, (f"{', '.join(unmarked)}: list it for the {marker!r} marker in tests/conftest.py "
                          f"(or among the exemptions there, saying why)")


def test_every_listed_file_and_test_exists():
    names = {p.name for p in SOURCES}
    for entry in [*PROCESS_FILES, *PROCESS_EXEMPT, *ARTEFACT_TESTS, *ARTEFACT_EXEMPT]:
        name, _, function = entry.partition("::")
        assert name in names, f"tests/conftest.py lists {name}, which does not exist"
        if function:
            assert re.search(rf"^def {function}\(", (TESTS / name).read_text(), re.M), \
                f"tests/conftest.py lists {entry}, which does not exist"
