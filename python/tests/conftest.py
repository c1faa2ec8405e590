import pathlib
import sys

# The tests run against the package source even when it is not installed.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
