import os
import pathlib

import tissue_scan_gym

# The tests run against the installed package (the wheel scripts/setup.sh builds and installs),
# not the source tree.
assert pathlib.Path(tissue_scan_gym.__file__).parent != pathlib.Path(__file__).resolve().parents[1] / "tissue_scan_gym", (
    "tissue_scan_gym imported from the source tree: install the wheel (scripts/setup.sh)"
)


def workspace_bin(name: str) -> pathlib.Path:
    """A binary of the workspace's build (`mact`, `tissue-scan`): $CARGO_TARGET_DIR, else the setup
    script's shared build directory, else the workspace's own `target/`."""
    repo = pathlib.Path(__file__).resolve().parents[2]
    targets = [os.environ.get("CARGO_TARGET_DIR"), pathlib.Path.home() / ".cache/tissuescan/target", repo / "target"]
    for target in filter(None, targets):
        for profile in ("release", "debug"):
            binary = pathlib.Path(target) / profile / name
            if os.access(binary, os.X_OK):
                return binary
    raise FileNotFoundError(f"no {name} in the workspace's build: cargo build --workspace --bins")
