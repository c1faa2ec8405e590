#!/usr/bin/env python3
"""Fails if the docs, the README or the sources speak of the order in which work was done
("session fourteen", "in the third session", "issue 12 acceptance"): they describe the project
as it is now, and its history lives in git.

    python3 scripts/check-present-tense.py [PATH ...]     (default: every tracked text file)

Prints each offending line as FILE:LINE: TEXT and exits 1 if there is one.
"""
from __future__ import annotations

import pathlib
import re
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parent.parent
ORDINALS = ("first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|"
            "fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth|twenty-[a-z]+")
NUMBERS = ("one|two|three|four|five|six|seven|eight|nine|ten|eleven|twelve|thirteen|fourteen|fifteen|sixteen|"
           "seventeen|eighteen|nineteen|twenty[a-z-]*|[0-9]+")
PHRASE = re.compile(
    rf"\bsession ({NUMBERS})\b"
    rf"|\b({ORDINALS}|last|previous|earlier|next) sessions?\b"
    r"|\b(issue|task) [0-9]+('s)? acceptance\b"
    r"|\bissue #?[0-9]+\b",
    re.I,
)
SUFFIXES = {".md", ".rs", ".py", ".sh", ".toml", ".yaml", ".yml", ".proto", ".txt", ".pyi", ".wgsl"}
# These name the phrases looked for: this file, and the test that plants them.
EXEMPT = {pathlib.Path("scripts/check-present-tense.py"), pathlib.Path("python/tests/test_docs.py")}


def tracked() -> list[pathlib.Path]:
    out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    return [pathlib.Path(p) for p in out.splitlines() if pathlib.Path(p).suffix in SUFFIXES or p == ".ci/run"]


def offences(paths: list[pathlib.Path], base: pathlib.Path) -> list[str]:
    found = []
    for rel in paths:
        if rel in EXEMPT:
            continue
        try:
            text = (base / rel).read_text()
        except (UnicodeDecodeError, FileNotFoundError):
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if PHRASE.search(line):
                found.append(f"{rel}:{number}: {line.strip()}")
    return found


def main(argv: list[str]) -> int:
    if argv:
        paths, base = [pathlib.Path(a) for a in argv], pathlib.Path.cwd()
    else:
        paths, base = tracked(), REPO
    found = offences(paths, base)
    for line in found:
        print(line)
    if found:
        print(f"\n{len(found)} line(s) speak of the order of work: the project describes what is true now "
              "(history belongs in git and in the issues' notes)")
        return 1
    print(f"{len(paths)} files describe the present")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
