"""The base install (`pip install lac-rl`, no extras) loads and runs an ONNX policy, with no JAX at all; the wheel
holds one import package, ``lac``."""

import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def declared_floors() -> dict[str, str]:
    """The base install's dependencies at their declared minimums (``name>=X`` in pyproject.toml -> X)."""
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    return dict(d.replace(" ", "").split(">=", 1) for d in deps)


WHEEL_MB = 20  # the wheel's stated ceiling: code, the zoo's artifacts and cards (its GIFs stay in the repository)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The distribution's wheel, built once for the module from a copy of this tree without its build outputs (a
    stale build/ folder would put whatever an older layout left there into the wheel)."""
    import shutil

    src, out = tmp_path_factory.mktemp("src") / "lac-rl", tmp_path_factory.mktemp("wheel")
    skip = (".git", ".venv", "build", "dist", "site", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*skip))
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(src)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    (whl,) = out.glob("lac_rl-*.whl")
    return whl


def test_the_wheel_installs_lac_alone_with_the_zoos_artifacts_and_cards(wheel):
    """Site-packages gains ``lac`` and its dist-info, nothing else (no top-level ``runtime`` or ``export`` for a
    user's own module of that name to shadow); the zoo's ONNX files and cards are in, its GIFs are not."""
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/", 1)[0] for n in names}
    assert top == {"lac", next(t for t in top if t.endswith(".dist-info"))}, top
    zoo = [n for n in names if n.startswith("lac/runtime/zoo_entries/")]
    for kind in ("policy.onnx", "card.json", "card.md"):
        assert len([n for n in zoo if n.endswith("/" + kind)]) >= 8, kind  # the eight shipped entries
    assert not [n for n in names if n.endswith(".gif")]
    assert "lac/py.typed" in names and "lac/runtime/policy.py" in names and "lac/export/artifact.py" in names
    assert wheel.stat().st_size < WHEEL_MB * 2**20, f"{wheel.stat().st_size / 2**20:.1f} MB"


@pytest.mark.parametrize("versions", ["newest", "floors"])
def test_base_install_serves_an_onnx_policy(versions, wheel, exported_runs, tmp_path):
    """``pip install lac-rl`` with the newest releases, and with numpy, gymnasium and onnxruntime pinned at their
    declared floors (what a robot's older Python has), serves the exported artifacts and the zoo's with no JAX; the
    installed package carries the zoo's artifacts and cards but not their GIFs, and its type information. It runs
    from a folder that holds a user's own ``runtime.py``, ``export.py`` and ``runtime/``, which shadow nothing."""
    venv = tmp_path / "base-venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    pins = []
    if versions == "floors":
        (tmp_path / "floors.txt").write_text("".join(f"{k}=={v}\n" for k, v in declared_floors().items()))
        pins = ["-c", str(tmp_path / "floors.txt")]
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", str(wheel), *pins], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    check = textwrap.dedent(f"""
        import importlib.util, sys
        from importlib.metadata import version
        from pathlib import Path
        import numpy as np
        import lac
        if {versions == "floors"!r}:
            got = {{k: version(k) for k in {sorted(declared_floors())!r}}}
            assert got == {declared_floors()!r}, got
        for name in ('zoo:scene-task1/lac-s', 'zoo:scene-task1/fql'):
            z = lac.load(name, seed=0)
            assert z.integrity == 'verified' and z.act(np.zeros(40)).shape == (5,), name
        zoo = Path(importlib.util.find_spec('lac.runtime').origin).parent / 'zoo_entries'
        assert list(zoo.glob('*/*/card.json')) and not list(zoo.glob('*/*/*.gif')), 'the zoo ships its GIFs'
        assert (Path(lac.__file__).parent / 'py.typed').exists()
        missing = [m for m in ('jax', 'flax', 'tensorflow', 'optax', 'ogbench', 'onnx')
                   if importlib.util.find_spec(m)]
        assert not missing, f'base install has {{missing}}'
        p = lac.load({str(exported_runs["lac-s"]["onnx"])!r})
        assert p.integrity == 'verified', p.integrity
        data = bytearray(open({str(exported_runs["lac-s"]["onnx"])!r}, 'rb').read())
        data[len(data) // 2] ^= 0x01  # one bit in the weights
        open('flipped.onnx', 'wb').write(bytes(data))
        try:
            lac.load('flipped.onnx')
            raise SystemExit('a corrupted ONNX file was served')
        except lac.LoadError as e:
            assert 'integrity check' in str(e), e
        a = p.act(np.zeros(55))
        b = p.act(np.zeros((4, 55)))
        assert a.shape == (5,) and b.shape == (4, 5) and a.dtype == np.float32
        print('ok', p.backend, p.action_space)
    """)
    user = tmp_path / "user"  # a user's project folder, first on sys.path for a script run there
    (user / "runtime").mkdir(parents=True)
    for shadow in (user / "runtime.py", user / "export.py", user / "runtime" / "__init__.py"):
        shadow.write_text("raise ImportError('a user module was imported in place of the package')\n")
    r = subprocess.run([str(py), "-c", check], capture_output=True, text=True, cwd=user)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("ok onnxruntime")
