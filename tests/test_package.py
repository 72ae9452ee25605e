import subprocess
import sys

import pytest


def test_import_lac_does_not_import_jax():
    code = (
        "import sys, lac; assert hasattr(lac, 'load'); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'tensorflow')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["data", "--help"],
        ["data", "generate", "--help"],
        ["data", "info", "--help"],
        ["train", "--help"],
        ["eval", "--help"],
        ["export", "--help"],
        ["bench", "--help"],
        ["bench", "latency", "--help"],
        ["bench", "plot", "--help"],
        ["report", "--help"],
        ["demo", "--help"],
    ],
)
def test_every_command_has_help(argv):
    r = subprocess.run([sys.executable, "-m", "lac.cli", *argv], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "usage: lac" in r.stdout
    # every help says what the command does, beyond the usage line
    assert len(r.stdout.splitlines()) > 4
