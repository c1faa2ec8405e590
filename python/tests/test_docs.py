"""The docs describe the project as it is: no phrase about the order in which work was done
(checked over every tracked file, and the check itself fails on a planted phrase), and the
command reference is what the programs' own help says."""
import pathlib
import subprocess
import sys

from conftest import workspace_bin

REPO = pathlib.Path(__file__).resolve().parents[2]


def run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "scripts" / script), *args], capture_output=True, text=True, cwd=REPO)


def test_docs_readme_and_sources_describe_the_present():
    done = run("check-present-tense.py")
    assert done.returncode == 0, done.stdout


def test_a_planted_phrase_about_the_order_of_work_fails(tmp_path: pathlib.Path):
    clean = tmp_path / "clean.md"
    clean.write_text("Eight sessions share one server; sessions one to eight each get an id.\n")
    assert run("check-present-tense.py", str(clean)).returncode == 0
    for phrase in ["Tried in the third session.", "Measured in session fourteen.", "Results (issue 12 acceptance)"]:
        planted = tmp_path / "planted.md"
        planted.write_text(f"# Results\n\n{phrase}\n")
        done = run("check-present-tense.py", str(planted))
        assert done.returncode == 1, f"{phrase!r} passed: {done.stdout}"
        assert f"{planted}:3:" in done.stdout, done.stdout


def test_the_command_reference_is_the_programs_help():
    bin_dir = str(workspace_bin("tissue-scan").parent)
    done = run("command-reference.py", "--check", "--bin-dir", bin_dir)
    assert done.returncode == 0, done.stdout + done.stderr
