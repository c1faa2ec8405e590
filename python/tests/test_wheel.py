"""The wheel on its own: installed into a fresh venv and run where there is no checkout, no cargo
and no build directory, the README's Python example works."""
import os
import pathlib
import re
import subprocess
import venv

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


def the_wheel() -> pathlib.Path:
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", pathlib.Path.home() / ".cache/tissuescan/target"))
    wheels = sorted((target / "wheels").glob("tissue_scan_gym-*.whl"))
    if not wheels:
        pytest.skip("no wheel built: run scripts/setup.sh (it builds the wheel)")
    return wheels[-1]


def readme_example() -> str:
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Python") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_wheel_alone_runs_the_readme_example(tmp_path):
    wheel = the_wheel()
    venv.create(tmp_path / "venv", with_pip=True)
    python = tmp_path / "venv" / "bin" / "python"
    install = subprocess.run(
        [python, "-m", "pip", "install", "-q", "--disable-pip-version-check", str(wheel)], capture_output=True, text=True, timeout=600
    )
    assert install.returncode == 0, install.stderr
    (tmp_path / "example.py").write_text(readme_example())
    home = tmp_path / "home"
    home.mkdir()
    # Nothing of the checkout or the build can be found from here: another HOME (no
    # ~/.cache/tissuescan), no CARGO_TARGET_DIR, no tissue-scan on PATH, no TISSUE_SCAN_*.
    env = {"HOME": str(home), "PATH": f"{python.parent}:/usr/bin:/bin"}
    run = subprocess.run([python, "example.py"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    score = float(re.search(r"expert score (\S+)", run.stdout).group(1))
    assert score > 90, run.stdout
    # The wheel's own server binary serves the gRPC backend, with the wheel's tissue models.
    grpc = subprocess.run(
        [python, "-c", "import gymnasium as gym, tissue_scan_gym; e = gym.make('TissueScan-v0', backend='grpc', image_size=32); "
         "e.reset(seed=1); print(e.unwrapped.address); e.close()"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )
    assert grpc.returncode == 0 and grpc.stdout.startswith("unix:"), grpc.stderr
